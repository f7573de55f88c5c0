"""A robot is a file: loading an MJCF scene into a Robot (joints, limits, its own bodies, end
effector, travelling links), and the one import point for the robot's kinematics
(`robot.kinematics`) and exact geometry (`robot.geometry`).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from vsm_jax.robot.geometry import add_probe_sphere as add_probe_sphere
from vsm_jax.robot.geometry import batched_gt_sdf as batched_gt_sdf
from vsm_jax.robot.geometry import gt_sdf_numpy as gt_sdf_numpy
from vsm_jax.robot.geometry import make_gt_sdf as make_gt_sdf
from vsm_jax.robot.geometry import mujoco_sphere_distance as mujoco_sphere_distance
from vsm_jax.robot.geometry import posed_geom_meshes as posed_geom_meshes
from vsm_jax.robot.geometry import posed_mesh as posed_mesh
from vsm_jax.robot.geometry import primitive_sdf as primitive_sdf
from vsm_jax.robot.geometry import sample_surface as sample_surface
from vsm_jax.robot.kinematics import Robot as Robot
from vsm_jax.robot.kinematics import _is_descendant as _is_descendant
from vsm_jax.robot.kinematics import check_qpos as check_qpos
from vsm_jax.robot.kinematics import ee_position as ee_position
from vsm_jax.robot.kinematics import forward as forward
from vsm_jax.robot.kinematics import full_qpos as full_qpos
from vsm_jax.robot.kinematics import is_descendant
from vsm_jax.robot.kinematics import make_chain_fk as make_chain_fk
from vsm_jax.robot.kinematics import make_geom_poser as make_geom_poser
from vsm_jax.robot.kinematics import sample_qpos as sample_qpos

ASSETS = Path(__file__).resolve().parents[2] / "assets"
MOVED_JOINTS = ("waist", "shoulder", "elbow", "wrist_angle")
# Short names for the shipped scenes; any other value is taken as a path to an MJCF file.
SCENES = {
    "widowx200": ASSETS / "widowx200" / "scene.xml",
    "widowx200_extended": ASSETS / "widowx200" / "scene_extended.xml",
}
_BOX, _CAPSULE, _SPHERE = (
    int(mujoco.mjtGeom.mjGEOM_BOX),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
)


def resolve_scene(name_or_path: str | Path) -> Path:
    p = SCENES.get(str(name_or_path), Path(name_or_path))
    if not p.is_file():
        raise FileNotFoundError(f"robot scene {name_or_path!r} not found (looked for {p})")
    return p


def load_robot(
    scene: str | Path = "widowx200",
    joint_names: tuple[str, ...] = MOVED_JOINTS,
    ee_site: str = "ee",
    travelling_from: str = "elbow",
) -> Robot:
    """Loads an MJCF scene. `travelling_from` names the joint whose body and descendants
    are the links that travel (the ones metrics must report on their own)."""
    path = resolve_scene(scene)
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # MuJoCo raises ValueError with its own parser message
        raise ValueError(f"could not load MJCF {path}: {e}") from e
    adr, lo, hi = [], [], []
    for name in joint_names:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValueError(f"joint {name!r} not in {path}")
        if not m.jnt_limited[jid]:
            raise ValueError(f"joint {name!r} in {path} has no range: sampling needs limits")
        adr.append(m.jnt_qposadr[jid])
        lo.append(m.jnt_range[jid, 0])
        hi.append(m.jnt_range[jid, 1])
    geom_ids = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0], dtype=np.int64)
    bad = [m.geom(g).name for g in geom_ids if m.geom_type[g] not in (_BOX, _CAPSULE, _SPHERE)]
    if bad:
        raise ValueError(f"robot geoms {bad} in {path} are not box/capsule/sphere")
    geom_body = m.geom_bodyid[geom_ids].astype(np.int64)
    tj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, travelling_from)
    if tj < 0:
        raise ValueError(f"joint {travelling_from!r} not in {path}")
    root = m.jnt_bodyid[tj]
    travelling = np.array([is_descendant(m, b, root) for b in geom_body])
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, ee_site)
    if sid < 0:
        raise ValueError(f"end-effector site {ee_site!r} not in {path}")
    return Robot(
        model=m,
        path=str(path),
        joint_names=tuple(joint_names),
        qpos_adr=np.array(adr, dtype=np.int64),
        lower=np.array(lo, dtype=np.float32),
        upper=np.array(hi, dtype=np.float32),
        geom_ids=geom_ids,
        geom_body=geom_body,
        travelling=travelling,
        ee_site=int(sid),
    )


_ROBOTS: dict = {}


def get_robot(robot_or_scene) -> Robot:
    """A Robot, loading a scene name/path once per process (so what is compiled for it, such
    as its observers, stays compiled)."""
    if isinstance(robot_or_scene, Robot):
        return robot_or_scene
    key = str(robot_or_scene)
    if key not in _ROBOTS:
        _ROBOTS[key] = load_robot(robot_or_scene)
    return _ROBOTS[key]
