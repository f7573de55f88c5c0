"""What the viewer shows, as pure functions of (model, robot, pose): no browser, no server.

`vsm_jax.viewer.app` only wires these to viser's widgets, so everything a panel draws can be
computed and checked without a browser: the learned zero level set at a pose and its
distance to the true surface, the true robot, the cameras, a dataset pose's cloud, exports.
Lengths are metres and angles radians; millimetres only in what is printed.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vsm_jax.core.box import SceneBox
from vsm_jax.core.model import kinematic_features, sdf_from_features
from vsm_jax.evaluation import mesh as M
from vsm_jax.robot import description as R
from vsm_jax.robot.cameras import Camera, cameras_from_model
from vsm_jax.training import checkpoint as ckpt

# Field arithmetic per precision name: (matmul dtype, sine). "fast" is what keeps a re-mesh
# under half a second on a 2-core CPU (bf16 GEMMs, polynomial sine; ~0.1 mm from f32).
PRECISIONS = {"fast": ("bfloat16", "fast"), "exact": ("float32", "exact")}


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    resolution: int = 96  # grid points along the scene box's longest side (narrow-band mesher)
    precision: str = "fast"  # field arithmetic: "fast" (bf16 + polynomial sine) or "exact" (f32)
    colour_range_mm: float = 5.0  # distance to the true surface at which the colours saturate
    min_component: float = 0.01  # keep mesh components with >= this share of the largest's faces
    chunk: int = 8192  # points per field call (a multiple of 8**3, the mesher's block)

    def __post_init__(self):
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"precision must be one of {sorted(PRECISIONS)}; got {self.precision!r}"
            )
        if not (isinstance(self.resolution, int) and 16 <= self.resolution <= 512):
            raise ValueError(f"resolution must be an integer in 16..512; got {self.resolution!r}")
        if not self.colour_range_mm > 0:
            raise ValueError(f"colour_range_mm must be positive; got {self.colour_range_mm}")


# --------------------------------------------------------------------------- model and robot


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """A self-model with the robot it was trained on (read from its config)."""

    params: dict
    config: dict
    robot: R.Robot
    scene_box: tuple
    source: str  # what was loaded, for the page
    directory: Path | None  # where heads trained for it sit (ee_head.npz, frame_head.npz)


def _config_path(path: Path) -> Path | None:
    """config.json of an exported model dir, a run dir, one of its step dirs or a params.npz."""
    for d in (path, path.parent) if path.is_dir() else (path.parent,):
        if (d / "config.json").is_file():
            return d / "config.json"
    return None


def load_model(checkpoint: str | Path | None = None, robot: str | None = None) -> Model:
    """A checkpoint (run dir, step dir, exported model dir or params.npz; None: the shipped
    model) with its robot. Raises FileNotFoundError / ValueError naming the problem."""
    path = Path(checkpoint) if checkpoint is not None else ckpt.PRETRAINED / "widowx200"
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    params = ckpt.load_checkpoint(path)
    cfg_file = _config_path(path)
    config = ckpt.read_json(cfg_file) if cfg_file else {}
    where = "the shipped model" if checkpoint is None else f"checkpoint {path}"
    rob = ckpt.checkpoint_robot(config, robot, where)
    J = int(params["net"]["kin_0"]["kernel"].shape[0])
    if J != rob.num_joints:
        raise ValueError(
            f"checkpoint {path} takes {J} joint angles but robot {rob.path} moves "
            f"{rob.num_joints} ({rob.joint_names})"
        )
    box = SceneBox.of(config["scene_box"]) if config.get("scene_box") else rob.scene_box
    src = "shipped model (vsm_jax.load_pretrained)" if checkpoint is None else str(path)
    directory = cfg_file.parent if cfg_file else (path if path.is_dir() else path.parent)
    return Model(params, config, rob, box, src, directory)


def home_pose(robot: R.Robot) -> np.ndarray:
    """All joints at zero, clipped into the limits (the sliders' start)."""
    return np.clip(np.zeros(robot.num_joints, np.float32), robot.lower, robot.upper)


# --------------------------------------------------------------------------- the learned body


@functools.cache
def _field_fns(precision: str):
    """(kinematic branch, points stage), jitted once per precision."""
    dtype, sine = PRECISIONS[precision]
    kin = jax.jit(lambda p, a: kinematic_features(p, a, dtype, sine))
    pts = jax.jit(
        lambda x, p, k: jax.vmap(sdf_from_features, in_axes=(None, 0, None, None, None))(
            p, x, k, dtype, sine
        )
    )
    return kin, pts


def learned_field(params: dict, q, precision: str = "fast") -> M.Field:
    """The self-model at joint angles q (radians) as a mesher field; the kinematic branch
    runs once per pose."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}; got {precision!r}")
    kin, pts = _field_fns(precision)
    return M.Field(pts, (params, kin(params, jnp.asarray(q, jnp.float32))))


def learned_surface(params: dict, q, scene_box, cfg: ViewConfig = ViewConfig()) -> M.Mesh:
    """The learned zero level set at q: the narrow-band mesher at cfg.resolution, floating
    blobs smaller than cfg.min_component of the largest component dropped."""
    return M.extract_mesh(
        learned_field(params, q, cfg.precision),
        scene_box,
        cfg.resolution,
        largest=True,
        min_component=cfg.min_component,
        chunk=cfg.chunk,
    )


def distance_to_truth(robot: R.Robot, q, points) -> np.ndarray:
    """Exact signed distance (metres, negative inside) from points to the true posed robot:
    MuJoCo's geometry, never the model's."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros(0, np.float32)
    return R.gt_sdf_numpy(robot, points, np.asarray(q, np.float32))


def error_colours(d_m, range_mm: float) -> np.ndarray:
    """uint8 RGB per signed distance: blue where the learned surface lies inside the true
    body, red outside, white on it; saturated at ±range_mm."""
    import matplotlib

    t = np.clip(np.asarray(d_m, np.float64) * 1e3 / range_mm, -1.0, 1.0)
    rgb = matplotlib.colormaps["RdBu_r"](0.5 + 0.5 * t)[..., :3]
    return np.round(rgb * 255).astype(np.uint8)


def colour_bar(range_mm: float, width: int = 300, height: int = 64) -> np.ndarray:
    """The legend of `error_colours` as an RGB image (H, W, 3) with ticks in mm."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.05, 0.55, 0.9, 0.35))
    ax.imshow(
        np.linspace(-1, 1, 256)[None],
        cmap="RdBu_r",
        aspect="auto",
        extent=(-range_mm, range_mm, 0, 1),
    )
    ax.set_yticks([])
    ticks = np.linspace(-range_mm, range_mm, 5)
    ax.set_xticks(ticks, [f"{t:+.1f}" if t else "0" for t in ticks], fontsize=7)
    ax.set_xlabel("distance to the true surface (mm): inside − / outside +", fontsize=7)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    return np.ascontiguousarray(img)


@dataclasses.dataclass(frozen=True)
class BodyView:
    """Everything the body panel draws for one pose."""

    q: np.ndarray  # (J,) radians
    mesh: M.Mesh  # the learned zero level set
    error_m: np.ndarray  # (V,) true signed distance of each learned vertex
    colours: np.ndarray  # (V, 3) uint8, error_colours(error_m)
    true_vertices: np.ndarray  # the posed robot's primitives (MuJoCo geometry)
    true_faces: np.ndarray
    seconds: float  # mesher time (the interactive budget is 0.5 s on 2 CPU cores)

    def stats(self) -> dict:
        e = np.abs(self.error_m) * 1e3
        if len(e) == 0:
            return {"faces": 0, "median_mm": None, "p95_mm": None, "seconds": self.seconds}
        return {
            "faces": int(len(self.mesh.faces)),
            "median_mm": float(np.median(e)),
            "p95_mm": float(np.percentile(e, 95)),
            "seconds": self.seconds,
        }


def true_body(robot: R.Robot, q) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the posed robot's MuJoCo primitives."""
    m = R.posed_mesh(robot, np.asarray(q, np.float64))
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)


def body_view(
    model: Model, q, cfg: ViewConfig = ViewConfig(), params: dict | None = None
) -> BodyView:
    """The learned surface at q, coloured by its distance to the true surface, and the true
    robot at q. `params` replaces the model's own (e.g. a recovered model)."""
    q = R.check_qpos(model.robot, np.asarray(q, np.float32), "joint angles")
    t0 = time.perf_counter()
    mesh = learned_surface(model.params if params is None else params, q, model.scene_box, cfg)
    seconds = time.perf_counter() - t0
    err = distance_to_truth(model.robot, q, mesh.vertices)
    tv, tf = true_body(model.robot, q)
    return BodyView(q, mesh, err, error_colours(err, cfg.colour_range_mm), tv, tf, seconds)


def pose_table(robot: R.Robot, q) -> str:
    """Markdown: each moved joint in radians and degrees (a slide joint in metres and mm)."""
    rows = [
        f"| {n} | {v:+.3f} {'m' if robot.slide[j] else 'rad'} | {robot.joint_text(j, v, signed=True)} |"
        for j, (n, v) in enumerate(zip(robot.joint_names, q))
    ]
    return "| joint | value | for people |\n| --- | --- | --- |\n" + "\n".join(rows)


# --------------------------------------------------------------------------- cameras and data


def quat_wxyz(rot) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (MuJoCo's conversion)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, np.float64).reshape(9))
    return q


def frustum(cam: Camera) -> dict:
    """A camera as viser draws it: vertical field of view (rad), aspect, and its pose in the
    base frame as (wxyz, position); both use OpenCV's axes (z forward, y down)."""
    T = np.asarray(cam.T_base_cam, np.float64)
    return {
        "name": cam.name,
        "fov": float(2 * np.arctan2(cam.height / 2, cam.fy)),
        "aspect": float(cam.width / cam.height),
        "wxyz": quat_wxyz(T[:3, :3]),
        "position": T[:3, 3].copy(),
    }


def rig_cameras(robot: R.Robot, meta: dict | None = None) -> tuple[Camera, ...]:
    """The cameras of a dataset (its meta.json) or, without one, those of the robot's MJCF."""
    if meta and meta.get("cameras"):
        return tuple(Camera.from_dict(c) for c in meta["cameras"])
    try:
        return cameras_from_model(robot.model, 640, 480)
    except ValueError:  # a robot file without cameras: nothing to draw
        return ()


def normal_colours(normals) -> np.ndarray:
    """uint8 RGB of unit normals ((n + 1) / 2), the usual way to see their directions."""
    n = np.asarray(normals, np.float64)
    return np.round(np.clip(0.5 * (n + 1.0), 0, 1) * 255).astype(np.uint8)


def normal_segments(points, normals, length: float = 0.01, every: int = 8) -> np.ndarray:
    """(n, 2, 3) line segments from every `every`-th point along its normal."""
    p = np.asarray(points, np.float32)[::every]
    n = np.asarray(normals, np.float32)[::every]
    return np.stack([p, p + length * n], axis=1)


def split_ids(dataset) -> dict[str, list[int]]:
    """Pose ids per split of a loaded dataset, the train and test splits first."""
    order = ("train", "test", "val")
    sp = {k: [int(i) for i in v] for k, v in dataset.split.items() if len(v)}
    return {k: sp[k] for k in sorted(sp, key=lambda k: order.index(k) if k in order else 9)}


def dataset_pose(dataset, pose_id: int) -> dict:
    """One pose of a dataset: its joint angles, fused cloud and normals."""
    n = len(dataset.qpos)
    if not 0 <= int(pose_id) < n:
        raise ValueError(f"pose id {pose_id} outside the dataset's 0..{n - 1}")
    i = int(pose_id)
    return {
        "qpos": np.asarray(dataset.qpos[i], np.float32),
        "points": np.asarray(dataset.points[i], np.float32),
        "normals": np.asarray(dataset.normals[i], np.float32),
    }


# --------------------------------------------------------------------------- export


def coloured_trimesh(mesh: M.Mesh, colours=None):
    import trimesh

    return trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False)


def export_bytes(mesh: M.Mesh, fmt: str, colours=None) -> bytes:
    """The mesh (with per-vertex colours) as a .ply or .glb file's bytes (trimesh)."""
    fmt = fmt.lower().lstrip(".")
    if fmt not in ("ply", "glb"):
        raise ValueError(f"export format must be 'ply' or 'glb'; got {fmt!r}")
    if len(mesh.faces) == 0:
        raise ValueError("nothing to export: the field has no zero level set in the box")
    buf = io.BytesIO()
    coloured_trimesh(mesh, colours).export(buf, file_type=fmt)
    return buf.getvalue()


def png_bytes(image) -> bytes:
    """An (H, W, 3|4) uint8 image as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    buf = io.BytesIO()
    mpimg.imsave(buf, np.asarray(image, np.uint8), format="png")
    return buf.getvalue()


# --------------------------------------------------------------------------- projection


def project(points, position, wxyz, fov: float, width: int, height: int) -> np.ndarray:
    """Image coordinates (n, 2) (x right, y down; pixel (row i, column j) covers
    [j, j+1) x [i, i+1), as WebGL rasterises) of world points in a pinhole view with OpenCV
    axes (viser's camera: pose T_world_camera as (wxyz, position), vertical fov in rad);
    NaN behind the camera. What a test uses to know where a link is drawn."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(wxyz, np.float64))
    rot = rot.reshape(3, 3)
    p = (np.asarray(points, np.float64) - np.asarray(position, np.float64)) @ rot
    f = 0.5 * height / np.tan(0.5 * fov)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack(
            [f * p[:, 0] / p[:, 2] + 0.5 * width, f * p[:, 1] / p[:, 2] + 0.5 * height], -1
        )
    uv[p[:, 2] <= 1e-6] = np.nan
    return uv


def footprint(uv, width: int, height: int, dilate: int = 0) -> np.ndarray:
    """Boolean (height, width) mask of the pixels under projected points (plus `dilate` px),
    for sampled surface points dense enough to cover their surface's image."""
    mask = np.zeros((height, width), bool)
    uv = np.asarray(uv)
    ok = np.all(np.isfinite(uv), axis=1)
    c = np.floor(uv[ok]).astype(int)
    inside = (c[:, 0] >= 0) & (c[:, 0] < width) & (c[:, 1] >= 0) & (c[:, 1] < height)
    c = c[inside]
    mask[c[:, 1], c[:, 0]] = True
    if dilate:
        from scipy.ndimage import binary_dilation

        mask = binary_dilation(mask, iterations=int(dilate))
    return mask
