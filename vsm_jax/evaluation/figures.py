"""Figures: headless renders of meshes (MuJoCo's renderer, `MUJOCO_GL=egl`) and charts.

Predicted meshes and the posed ground-truth robot go through the same renderer: each mesh
becomes an mjsMesh in a small MjSpec scene (floor, two lights, a free camera), so every
figure shares one look. Images are uint8 (H, W, 3).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vsm_jax.robot.description import posed_mesh

PRED_RGBA = (0.85, 0.45, 0.2, 1.0)
GT_RGBA = (0.35, 0.55, 0.85, 1.0)
# A view of the paper's scene box from the front-left, a little above the base.
DEFAULT_VIEW = {"lookat": (0.0, 0.0, 0.22), "distance": 1.0, "azimuth": 135.0, "elevation": -20.0}


def robot_view(robot) -> dict:
    """DEFAULT_VIEW's angles on `robot`'s scene box: looking at a point a quarter of the way
    up the box above its centre, from 1.1 times its longest side (the paper's box gives
    DEFAULT_VIEW); the floor where the robot's is."""
    box = robot.scene_box
    lo, hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
    centre = (lo + hi) / 2
    lookat = (float(centre[0]), float(centre[1]), float(lo[2] + 0.26 * (hi[2] - lo[2])))
    return {
        **DEFAULT_VIEW,
        "lookat": lookat,
        "distance": 1.1 * box.longest_side,
        "floor_z": float(robot.floor_z),
        "floor_size": 1.7 * box.longest_side,
    }


def _as_vf(mesh):
    """(vertices, faces) of a vsm_jax.mesh.Mesh or a trimesh.Trimesh."""
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32)


def render_meshes(
    meshes, rgbas=None, view: dict | None = None, size=(480, 480), floor: bool = True
) -> np.ndarray:
    """Renders meshes (metres, base frame) together into one RGB image. `view`: camera
    (lookat, distance, azimuth, elevation) and floor (floor_z, floor_size) over
    DEFAULT_VIEW's; `robot_view(robot)` frames a robot's scene box."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    rgbas = rgbas or [PRED_RGBA] * len(meshes)
    view = {"floor_z": 0.0, "floor_size": 1.5, **DEFAULT_VIEW, **(view or {})}
    spec = mujoco.MjSpec()
    spec.visual.global_.offwidth, spec.visual.global_.offheight = int(size[1]), int(size[0])
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[1.0, 1.0, 1.0],
        rgb2=[0.8, 0.84, 0.9],
        width=64,
        height=64,
    )
    la, d = np.asarray(view["lookat"], np.float64), float(view["distance"])
    spec.worldbody.add_light(  # above and to one side, at the paper's box's proportions
        pos=(la + d * np.array([0.5, -0.5, 1.58])).tolist(),
        dir=[-0.3, 0.3, -1.0],
        diffuse=[0.5, 0.5, 0.5],
    )
    if floor:
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[view["floor_size"], view["floor_size"], 0.01],
            pos=[view["lookat"][0], view["lookat"][1], view["floor_z"]],
            rgba=[0.92, 0.92, 0.9, 1],
            contype=0,
            conaffinity=0,
        )
    for k, (mesh, rgba) in enumerate(zip(meshes, rgbas)):
        v, f = _as_vf(mesh)
        if len(f) == 0:
            continue
        me = spec.add_mesh(name=f"m{k}", uservert=v.ravel(), userface=f.ravel())
        me.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # open meshes have no volume
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"m{k}",
            rgba=list(rgba),
            contype=0,
            conaffinity=0,
        )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = view["lookat"]
    cam.distance, cam.azimuth, cam.elevation = view["distance"], view["azimuth"], view["elevation"]
    with mujoco.Renderer(model, int(size[0]), int(size[1])) as r:
        r.update_scene(data, cam)
        return r.render().copy()


def render_robot(robot, q, rgba=GT_RGBA, **kw) -> np.ndarray:
    """The exact posed robot (its primitives) in the same look as a predicted mesh, framed
    by `robot_view(robot)` unless a `view` is given."""
    kw.setdefault("view", robot_view(robot))
    return render_meshes([posed_mesh(robot, q)], [rgba], **kw)


def save_png(img: np.ndarray, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, img)
    return path


def image_grid(
    rows: list[list[np.ndarray]], row_labels=None, col_labels=None, title=None, path=None
):
    """A grid of images with labels (matplotlib); returns the figure, saved if `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nr, nc = len(rows), max(len(r) for r in rows)
    fig, axes = plt.subplots(
        nr, nc, figsize=(2.4 * nc, 2.4 * nr + (0.4 if title else 0)), squeeze=False
    )
    for i in range(nr):
        for j in range(nc):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_visible(False)
            if j < len(rows[i]):
                ax.imshow(rows[i][j])
            if row_labels and j == 0:
                ax.set_ylabel(row_labels[i], fontsize=11)
            if col_labels and i == 0 and j < len(col_labels):
                ax.set_title(col_labels[j], fontsize=9)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110)
        plt.close(fig)
    return fig


def bar_chart(
    groups: dict[str, dict[str, tuple[float, float]]], ylabel: str, title: str = "", path=None
):
    """Grouped bars with error bars: groups[group][method] = (value, error) (paper Fig. 4A:
    ours vs nearest neighbour vs random)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(groups)
    methods = list(dict.fromkeys(m for g in groups.values() for m in g))
    colors = {"ours": "#d9733a", "nearest neighbour": "#6a8fbf", "random": "#9a9a9a"}
    w = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.9 * len(names), 3.6))
    for k, m in enumerate(methods):
        vals = [groups[g].get(m, (np.nan, 0.0)) for g in names]
        x = np.arange(len(names)) + (k - (len(methods) - 1) / 2) * w
        bars = ax.bar(
            x,
            [v for v, _ in vals],
            w,
            yerr=[e for _, e in vals],
            capsize=3,
            label=m,
            color=colors.get(m),
        )
        for b, (v, _) in zip(bars, vals):
            if np.isfinite(v):
                ax.annotate(
                    f"{v:.1f}",
                    (b.get_x() + b.get_width() / 2, v),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    xytext=(0, 2),
                    textcoords="offset points",
                )
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels(names)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig
