"""Geometric fidelity of the primitive WidowX 200 MJCF against the published Interbotix URDF.

    python -m experiments.fidelity --urdf /work/shared/reference/wx200/wx200_gripper.urdf \
        [--poses 20 --samples 100000 --seed 0 --out assets/widowx200/FIDELITY.json]

Both models are posed with ``mj_kinematics`` at the same random joint angles (waist, shoulder,
elbow, wrist_angle uniform within their limits, wrist_rotate = 0). For each pose we build a
world-frame surface mesh of each model (URDF: its STL meshes; ours: box / capsule / sphere
primitives), sample points uniformly on the surfaces, and report the symmetric Chamfer-L1
distance ``0.5 * (mean_nn(pred -> ref) + mean_nn(ref -> pred))`` in metres, overall and per link
(each link's share: the whole-arm nearest-neighbour distances averaged over the points sampled
on that link, both directions). Our model's points are drawn on the surface of the union of its
primitives (points inside another primitive are rejected), which is what rendering and the
ground-truth SDF see. The FK check is the
largest distance between same-named body frames over all poses; it must be ~0.

The reference files are only read from where they are; nothing is copied into the project.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from vsm_jax.cli.common import parser, run
from vsm_jax.robot.geometry import geom_local_mesh, posed_geoms_sdf
from vsm_jax.training.checkpoint import writing

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MJCF = REPO / "assets" / "widowx200" / "robot.xml"
MOVED_JOINTS = ("waist", "shoulder", "elbow", "wrist_angle")
LINKS = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_link",
    "gripper_link",
)
PACKAGE_PREFIX = re.compile(r"package://[^\"']*?/meshes_wx200/")


# ----------------------------------------------------------------------------- loading


def load_urdf(urdf_path: str | os.PathLike) -> mujoco.MjModel:
    """Load the Interbotix URDF into MuJoCo with its meshes taken from ``<urdf dir>/meshes``."""
    urdf_path = Path(urdf_path)
    if not urdf_path.is_file():
        raise FileNotFoundError(
            f"URDF not found: {urdf_path} (pass --urdf pointing at wx200_gripper.urdf; "
            "its meshes/ folder must sit next to it)"
        )
    mesh_dir = urdf_path.parent / "meshes"
    if not mesh_dir.is_dir():
        raise FileNotFoundError(f"mesh folder not found next to the URDF: {mesh_dir}")
    text = urdf_path.read_text()
    text = PACKAGE_PREFIX.sub("", text)
    # The material texture is not needed (and not shipped); drop it so the loader never looks.
    text = re.sub(r"<texture[^>]*/>", "", text)
    mj_elem = (
        f'<mujoco><compiler meshdir="{mesh_dir.resolve()}/" discardvisual="false" '
        'fusestatic="false"/></mujoco>'
    )
    text, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + mj_elem, text, count=1)
    if n != 1:
        raise ValueError(f"no <robot> element in {urdf_path}")
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
        f.write(text)
        tmp = f.name
    try:
        return mujoco.MjModel.from_xml_path(tmp)
    finally:
        os.unlink(tmp)


def body_names(m: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i).lstrip("/") for i in range(m.nbody)]


def joint_qpos_adr(m: mujoco.MjModel, name: str) -> int:
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        raise KeyError(f"joint {name!r} missing from model")
    return int(m.jnt_qposadr[jid])


# ----------------------------------------------------------------------------- meshes


def urdf_link_meshes(m: mujoco.MjModel) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(body id, local vertices in geom frame, faces) for each distinct mesh geom.

    The URDF's visual and collision elements give two identical geoms per link; keep one.
    """
    out, seen = [], set()
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = int(m.geom_dataid[g])
        body = int(m.geom_bodyid[g])
        key = (body, mid, tuple(np.round(m.geom_pos[g], 9)), tuple(np.round(m.geom_quat[g], 9)))
        if key in seen:
            continue
        seen.add(key)
        va, nv = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        fa, nf = m.mesh_faceadr[mid], m.mesh_facenum[mid]
        verts = np.array(m.mesh_vert[va : va + nv], dtype=np.float64)
        faces = np.array(m.mesh_face[fa : fa + nf], dtype=np.int64)
        out.append((g, body, verts, faces))
    return out


def primitive_mesh(m: mujoco.MjModel, g: int) -> trimesh.Trimesh:
    """Local-frame triangle mesh of a primitive geom (the robot module's)."""
    return geom_local_mesh(m, g)


def _triangles_world(parts, d):
    tri_list, body_list, area_list, geom_list = [], [], [], []
    for g, body, mesh in parts:
        R = d.geom_xmat[g].reshape(3, 3)
        tri_list.append(mesh.triangles @ R.T + d.geom_xpos[g])  # (F, 3, 3) world
        area_list.append(mesh.area_faces)
        body_list.append(np.full(len(mesh.faces), body, dtype=np.int64))
        geom_list.append(np.full(len(mesh.faces), g, dtype=np.int64))
    return (
        np.concatenate(tri_list),
        np.concatenate(area_list),
        np.concatenate(body_list),
        np.concatenate(geom_list),
    )


def _sample_triangles(tris, areas, n, rng):
    idx = rng.choice(len(tris), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tris[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0]), idx


def world_points(
    parts: list[tuple[int, int, trimesh.Trimesh]],
    d: mujoco.MjData,
    n: int,
    rng: np.random.Generator,
    m_union: mujoco.MjModel | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``n`` points uniformly (by area) on the posed parts.

    ``parts`` is a list of (geom id, link index, local mesh). Returns points (n, 3) and the link
    index each point was sampled from (n,). Triangles are moved with geom_xpos / geom_xmat.

    With ``m_union`` (our primitive model) the points are drawn on the surface of the *union* of
    the primitives: points that lie inside another primitive (or on a coincident face of an
    earlier one) are rejected, so overlapping primitives do not add hidden interior surface.
    That union is what the renderer and the ground-truth SDF see.
    """
    tris, areas, links, geoms = _triangles_world(parts, d)
    if m_union is None:
        pts, idx = _sample_triangles(tris, areas, n, rng)
        return pts, links[idx]
    got_p, got_l, have = [], [], 0
    eps = 1e-7
    gids = np.array([g for g, _, _ in parts])
    # Only primitive pairs whose bounding spheres meet can hide each other's surface.
    c, rb = d.geom_xpos[gids], m_union.geom_rbound[gids]
    meet = np.linalg.norm(c[:, None] - c[None], axis=-1) <= rb[:, None] + rb[None] + 1e-6
    while have < n:
        k = int(1.6 * (n - have)) + 1024
        pts, idx = _sample_triangles(tris, areas, k, rng)
        src = np.searchsorted(gids, geoms[idx]) if np.all(np.diff(gids) > 0) else None
        if src is None:
            src = np.array([int(np.flatnonzero(gids == g)[0]) for g in geoms[idx]])
        s = posed_geoms_sdf(m_union, d, gids, pts)  # (k, G): every point against every geom
        other = meet[src] & (np.arange(len(gids))[None, :] != src[:, None])
        # hidden inside another primitive, or on a coincident face of an earlier one
        hidden = other & ((s < -eps) | ((np.abs(s) <= eps) & (gids[None, :] < gids[src][:, None])))
        keep = ~hidden.any(1)
        got_p.append(pts[keep])
        got_l.append(links[idx][keep])
        have += int(keep.sum())
    return np.concatenate(got_p)[:n], np.concatenate(got_l)[:n]


def nn_distances(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour distances a -> b and b -> a."""
    da, _ = cKDTree(b, balanced_tree=False, compact_nodes=False).query(a, workers=-1)
    db, _ = cKDTree(a, balanced_tree=False, compact_nodes=False).query(b, workers=-1)
    return da, db


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer-L1: 0.5 * (mean nn distance a -> b + mean nn distance b -> a)."""
    da, db = nn_distances(a, b)
    return 0.5 * (float(da.mean()) + float(db.mean()))


# ----------------------------------------------------------------------------- main


def evaluate(
    urdf: str | os.PathLike,
    mjcf: str | os.PathLike = DEFAULT_MJCF,
    poses: int = 20,
    samples: int = 100_000,
    seed: int = 0,
) -> dict:
    m_ref = load_urdf(urdf)
    m_ours = mujoco.MjModel.from_xml_path(str(mjcf))
    d_ref, d_ours = mujoco.MjData(m_ref), mujoco.MjData(m_ours)

    names_ref, names_ours = body_names(m_ref), body_names(m_ours)
    common = [n for n in names_ours if n in names_ref and n != "world"]
    missing = [n for n in LINKS if n not in common]
    if missing:
        raise KeyError(f"links missing from one of the models: {missing}")

    ref_parts = [
        (g, body, trimesh.Trimesh(v, f, process=False)) for g, body, v, f in urdf_link_meshes(m_ref)
    ]
    ours_parts = []
    for g in range(m_ours.ngeom):
        ours_parts.append((g, int(m_ours.geom_bodyid[g]), primitive_mesh(m_ours, g)))

    # Map body ids of both models onto link indices (0..5) for per-link statistics.
    ref_link = {names_ref.index(n): i for i, n in enumerate(LINKS)}
    ours_link = {names_ours.index(n): i for i, n in enumerate(LINKS)}
    ref_parts = [(g, ref_link[b], mesh) for g, b, mesh in ref_parts]
    ours_parts = [(g, ours_link[b], mesh) for g, b, mesh in ours_parts]

    adr_ref = {j: joint_qpos_adr(m_ref, j) for j in MOVED_JOINTS + ("wrist_rotate",)}
    adr_ours = {j: joint_qpos_adr(m_ours, j) for j in MOVED_JOINTS + ("wrist_rotate",)}
    lo_hi = []
    for j in MOVED_JOINTS:
        jid = mujoco.mj_name2id(m_ref, mujoco.mjtObj.mjOBJ_JOINT, j)
        lo_hi.append(m_ref.jnt_range[jid])
    lo_hi = np.array(lo_hi)

    rng = np.random.default_rng(seed)
    qs = rng.uniform(lo_hi[:, 0], lo_hi[:, 1], size=(poses, len(MOVED_JOINTS)))
    fk_err = 0.0
    per_pose, per_link = [], {n: [] for n in LINKS}
    bid_ref = [names_ref.index(n) for n in common]
    bid_ours = [names_ours.index(n) for n in common]
    for q in qs:
        d_ref.qpos[:] = 0.0
        d_ours.qpos[:] = 0.0
        for j, a in zip(MOVED_JOINTS, q, strict=True):
            d_ref.qpos[adr_ref[j]] = a
            d_ours.qpos[adr_ours[j]] = a
        mujoco.mj_kinematics(m_ref, d_ref)
        mujoco.mj_kinematics(m_ours, d_ours)
        fk_err = max(
            fk_err,
            float(np.linalg.norm(d_ref.xpos[bid_ref] - d_ours.xpos[bid_ours], axis=1).max()),
        )
        p_ref, l_ref = world_points(ref_parts, d_ref, samples, rng)
        p_ours, l_ours = world_points(ours_parts, d_ours, samples, rng, m_union=m_ours)
        d_pred, d_gt = nn_distances(p_ours, p_ref)
        per_pose.append(0.5 * (float(d_pred.mean()) + float(d_gt.mean())))
        # Per link: the whole-arm nearest-neighbour distances of the points sampled on that link
        # (ours -> reference and reference -> ours), i.e. each link's share of the arm's error.
        for i, n in enumerate(LINKS):
            a, b = d_pred[l_ours == i], d_gt[l_ref == i]
            if len(a) and len(b):
                per_link[n].append(0.5 * (float(a.mean()) + float(b.mean())))

    per_pose = np.array(per_pose)
    return {
        "urdf": str(Path(urdf).resolve()),
        "mjcf": str(Path(mjcf).resolve().relative_to(REPO))
        if Path(mjcf).resolve().is_relative_to(REPO)
        else str(mjcf),
        "poses": poses,
        "samples": samples,
        "seed": seed,
        "joints": list(MOVED_JOINTS),
        "fk_max_frame_error_m": fk_err,
        "fk_bodies": common,
        "chamfer_l1_m": {
            "mean": float(per_pose.mean()),
            "median": float(np.median(per_pose)),
            "min": float(per_pose.min()),
            "max": float(per_pose.max()),
            "per_pose": [float(x) for x in per_pose],
        },
        "chamfer_l1_per_link_m": {
            n: {"mean": float(np.mean(v)), "median": float(np.median(v))}
            for n, v in per_link.items()
            if v
        },
    }


def print_table(res: dict) -> None:
    c = res["chamfer_l1_m"]
    print(f"poses={res['poses']} samples={res['samples']} seed={res['seed']}")
    print(f"FK max body-frame error: {res['fk_max_frame_error_m']:.3e} m")
    print(f"{'link':<16}{'mean [mm]':>12}{'median [mm]':>14}")
    print("-" * 42)
    for n, v in res["chamfer_l1_per_link_m"].items():
        print(f"{n:<16}{1e3 * v['mean']:>12.2f}{1e3 * v['median']:>14.2f}")
    print("-" * 42)
    print(f"{'whole arm':<16}{1e3 * c['mean']:>12.2f}{1e3 * c['median']:>14.2f}")
    print(f"(whole-arm min {1e3 * c['min']:.2f} mm, max {1e3 * c['max']:.2f} mm)")


def main(argv: list[str] | None = None) -> int:
    ap = parser("python -m experiments.fidelity", __doc__.split("\n\n")[0])
    ap.add_argument("--urdf", required=True, help="path to wx200_gripper.urdf (meshes/ next to it)")
    ap.add_argument("--mjcf", default=str(DEFAULT_MJCF), help="our primitive MJCF")
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--samples", type=int, default=100_000, help="surface points per model")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write results JSON here")
    args = ap.parse_args(argv)
    if not Path(args.urdf).is_file():
        raise FileNotFoundError(f"--urdf {args.urdf!r} does not exist or is not a file")
    t0 = time.perf_counter()
    res = evaluate(args.urdf, args.mjcf, args.poses, args.samples, args.seed)
    res["seconds"] = round(time.perf_counter() - t0, 2)
    print_table(res)
    print(f"({res['seconds']:.1f} s)")
    if args.out:
        out = Path(args.out)
        with writing(out):
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    run(main, "python -m experiments.fidelity")
