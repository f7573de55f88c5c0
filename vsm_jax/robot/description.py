"""A robot is a file: any MJCF or URDF MuJoCo loads becomes a Robot, with defaults derived
from the file and each of them overridable:

- moved joints: every hinge and slide joint of the robot (`joints` to choose; the rest stay
  at their reference pose). An unlimited hinge gets +-pi.
- the robot: the kinematic tree that holds the moved joints (`root_body` to choose); props
  (other trees, free bodies) and world geometry other than the floor are removed from the
  observation scene, so they are neither rendered nor part of the ground truth.
- end effector: a named site or body (`ee`), else the deepest body (where the tree ends in
  several equally deep tips, their nearest common ancestor) and its first site.
- travelling links: a named body's subtree (`travelling`), else the body holding the third
  moved joint and everything below it (the WidowX's forearm onward).
- scene box: `scene_box`, else the file's `<numeric name="vsm_scene_box">`, else the true
  geometry's bounds over sampled poses plus a margin, standing on the floor.
- floor: the file's upward-facing world plane, else one added under the robot's base.
- cameras: a cameras JSON or list (intrinsics + T_base_cam) first, then the file's
  world-fixed cameras, else the paper's five-camera rig placed to see the whole box.

This module is also the one import point for the robot's kinematics (`robot.kinematics`) and
exact geometry (`robot.geometry`).
"""

from __future__ import annotations

import dataclasses
import json
import re
import warnings
from pathlib import Path

import mujoco
import numpy as np

from vsm_jax.core.box import SceneBox
from vsm_jax.robot import cameras as camlib
from vsm_jax.robot.geometry import (
    PLANE_TYPE,
    SUPPORTED_TYPES,
    TYPE_NAMES,
    geometry_bounds,
    raw_surface_samples,
)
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
from vsm_jax.robot.kinematics import ee_axis as ee_axis
from vsm_jax.robot.kinematics import ee_position as ee_position
from vsm_jax.robot.kinematics import forward as forward
from vsm_jax.robot.kinematics import full_qpos as full_qpos
from vsm_jax.robot.kinematics import is_descendant
from vsm_jax.robot.kinematics import make_chain_fk as make_chain_fk
from vsm_jax.robot.kinematics import make_geom_poser as make_geom_poser
from vsm_jax.robot.kinematics import sample_qpos as sample_qpos

ASSETS = Path(__file__).resolve().parents[2] / "assets"
MOVED_JOINTS = ("waist", "shoulder", "elbow", "wrist_angle")  # the shipped WidowX scene's
# Short names for the shipped scenes; any other value is taken as a path to a robot file.
SCENES = {
    "widowx200": ASSETS / "widowx200" / "scene.xml",
    "widowx200_extended": ASSETS / "widowx200" / "scene_extended.xml",
}
_HINGE, _SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
_JOINT_TYPES = {int(v): k[len("mjJNT_") :].lower() for k, v in mujoco.mjtJoint.__members__.items()}
BOX_MARGIN = 0.05  # derived scene box: this fraction of its longest side added all round
MIN_BOX_MARGIN = 0.02  # metres, at least
BOX_POSES = 256  # random poses the derived box and the clipped fraction are measured over
FLOOR_NAME = "vsm_floor"
EE_SITE = "vsm_ee"


def resolve_scene(name_or_path: str | Path) -> Path:
    p = SCENES.get(str(name_or_path), Path(name_or_path))
    if not p.is_file():
        raise FileNotFoundError(f"robot file {str(name_or_path)!r} not found (looked for {p})")
    return p


# --------------------------------------------------------------------------- reading a file


def _first_line(e: Exception) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0] if lines else type(e).__name__


def _is_urdf(path: Path) -> bool:
    if path.suffix.lower() == ".urdf":
        return True
    head = path.read_text(errors="replace")[:4096]
    return re.search(r"<robot\b", head) is not None and "<mujoco" not in head


def _find_mesh(name: str, base: Path, meshdir: str, strip: bool) -> Path | None:
    """A mesh file as MuJoCo would find it, else (ROS `package://` paths, meshes in a
    sub-folder) by its name under the file's folder."""
    raw = name
    if raw.startswith("package://"):
        raw = raw[len("package://") :].split("/", 1)[-1]
    p = Path(raw)
    cands = []
    if p.is_absolute():
        cands.append(p)
    else:
        rel = Path(p.name) if strip else p
        cands += [base / meshdir / rel, base / rel, base / p]
    for c in cands:
        if c.is_file():
            return c.resolve()
    hits = sorted(base.rglob(p.name)) if base.is_dir() else []
    return hits[0].resolve() if hits else None


def read_spec(path: Path) -> tuple[mujoco.MjSpec, bool]:
    """(MjSpec of the file with every mesh path resolved, whether it is a URDF). A URDF keeps
    its visual geometry (what cameras see) and its fixed links as bodies."""
    urdf = _is_urdf(path)
    try:
        if urdf:
            text = path.read_text()
            if "<mujoco" not in text:
                tag = '<mujoco><compiler discardvisual="false" fusestatic="false"/></mujoco>'
                text = re.sub(r"(<robot\b[^>]*>)", lambda mt: mt.group(1) + tag, text, count=1)
            spec = mujoco.MjSpec.from_string(text)
        else:
            spec = mujoco.MjSpec.from_file(str(path))
    except Exception as e:  # MuJoCo raises ValueError with its own parser message
        raise ValueError(f"could not load {path}: {_first_line(e)}") from e
    base = path.resolve().parent
    strip = bool(spec.strippath) or urdf
    for mesh in spec.meshes:
        if not mesh.file:
            continue
        found = _find_mesh(mesh.file, base, spec.meshdir or "", strip)
        if found is None:
            raise FileNotFoundError(
                f"mesh file {mesh.file!r} (mesh {mesh.name!r}) of {path} not found "
                f"(looked in {base / (spec.meshdir or '')} and below {base})"
            )
        mesh.file = str(found)
    spec.strippath = False
    spec.meshdir = ""
    if urdf:
        spec.compiler.fusestatic = False
    return spec, urdf


def _compile(spec: mujoco.MjSpec, path) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as e:
        if "mass and inertia" not in str(e):
            raise ValueError(f"could not compile {path}: {_first_line(e)}") from e
    # Links with geometry but no mass (a URDF's visual-only links): the robot is posed
    # kinematically here, so a token inertia lets it compile.
    for b in spec.bodies:
        if not b.explicitinertial:
            b.explicitinertial, b.mass, b.inertia = True, 1e-3, [1e-6, 1e-6, 1e-6]
    try:
        return spec.compile()
    except Exception as e:
        raise ValueError(f"could not compile {path}: {_first_line(e)}") from e


def _custom_text(m: mujoco.MjModel, name: str) -> str | None:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXT, name)
    if i < 0:
        return None
    a, n = m.text_adr[i], m.text_size[i]
    return bytes(m.text_data[a : a + n]).split(b"\0", 1)[0].decode()


def _custom_numeric(m: mujoco.MjModel, name: str) -> np.ndarray | None:
    i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if i < 0:
        return None
    a, n = m.numeric_adr[i], m.numeric_size[i]
    return np.array(m.numeric_data[a : a + n])


# --------------------------------------------------------------------------- the robot's tree


def _top(m: mujoco.MjModel, b: int) -> int:
    """The child of the world whose tree holds body b."""
    while m.body_parentid[b] != 0:
        b = int(m.body_parentid[b])
    return b


def _depth(m: mujoco.MjModel, b: int) -> int:
    d = 0
    while b > 0:
        b, d = int(m.body_parentid[b]), d + 1
    return d


def _body_id(m: mujoco.MjModel, name: str, what: str, path) -> int:
    b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
    if b < 0:
        names = [m.body(i).name for i in range(1, m.nbody)]
        raise ValueError(f"{what} {name!r} is not a body of {path} (bodies: {names})")
    return b


def _movable(m: mujoco.MjModel, under: int | None = None) -> list[int]:
    return [
        j
        for j in range(m.njnt)
        if m.jnt_type[j] in (_HINGE, _SLIDE)
        and (under is None or is_descendant(m, int(m.jnt_bodyid[j]), under))
    ]


def _choose_tree(m: mujoco.MjModel, joints, root_body, path) -> tuple[int, list[int]]:
    """(root body id, moved joint ids)."""
    if joints is not None:
        ids = []
        for name in joints:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if j < 0:
                have = [m.joint(i).name for i in _movable(m)]
                raise ValueError(f"joint {name!r} not in {path} (hinge/slide joints: {have})")
            if m.jnt_type[j] not in (_HINGE, _SLIDE):
                kind = _JOINT_TYPES.get(int(m.jnt_type[j]), "?")
                raise ValueError(
                    f"joint {name!r} of {path} is a {kind} joint: only hinge and slide joints can be moved"
                )
            ids.append(j)
        if len(set(ids)) != len(ids):
            raise ValueError(f"joints {list(joints)} name a joint twice")
    if root_body is not None:
        root = _body_id(m, root_body, "root body", path)
    elif joints is not None:
        tops = {_top(m, int(m.jnt_bodyid[j])) for j in ids}
        if len(tops) > 1:
            raise ValueError(
                f"joints {list(joints)} lie in several trees ({sorted(m.body(b).name for b in tops)}); "
                "pass root_body"
            )
        root = tops.pop()
    else:
        tops = {}
        for j in _movable(m):
            t = _top(m, int(m.jnt_bodyid[j]))
            tops[t] = tops.get(t, 0) + 1
        if not tops:
            raise ValueError(f"{path} has no movable joint (hinge or slide): nothing to learn")
        root = max(tops, key=lambda t: (tops[t], -t))  # most joints; the first on a tie
    if joints is None:
        ids = _movable(m, root)
        if not ids:
            raise ValueError(
                f"no movable joint (hinge or slide) under body {m.body(root).name!r} of {path}"
            )
    for j in ids:
        if not is_descendant(m, int(m.jnt_bodyid[j]), root):
            raise ValueError(
                f"joint {m.joint(j).name!r} is not in the tree of body {m.body(root).name!r}"
            )
    return root, ids


def _limits(m: mujoco.MjModel, ids, path) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for j in ids:
        if m.jnt_limited[j]:
            a, b = m.jnt_range[j]
        elif m.jnt_type[j] == _HINGE:
            a, b = -np.pi, np.pi  # an unlimited hinge: one full turn
        else:
            raise ValueError(
                f"slide joint {m.joint(j).name!r} of {path} has no range: give it one to sample"
            )
        if not b > a:
            raise ValueError(f"joint {m.joint(j).name!r} of {path} has an empty range [{a}, {b}]")
        lo.append(a)
        hi.append(b)
    return np.array(lo, np.float32), np.array(hi, np.float32)


def _visible(m: mujoco.MjModel, g: int) -> bool:
    """Drawn by MuJoCo's default renderer: group 0-2 and not fully transparent."""
    mat = m.geom_matid[g]
    alpha = m.mat_rgba[mat, 3] if mat >= 0 else m.geom_rgba[g, 3]
    return m.geom_group[g] < 3 and alpha > 0


def _is_floor(m: mujoco.MjModel, g: int) -> bool:
    """An upward-facing plane on the world body."""
    if m.geom_type[g] != PLANE_TYPE or m.geom_bodyid[g] != 0:
        return False
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.geom_quat[g])
    return R.reshape(3, 3)[2, 2] > 0.999


def _prune(spec: mujoco.MjSpec, m: mujoco.MjModel, root: int, urdf: bool) -> None:
    """Removes what is not the robot from the observation scene: other trees (props, free
    bodies), geoms above the robot's root, world geometry except floors, and, in a URDF,
    collision geoms of links that have visual ones. `m` is `spec` compiled."""
    keep_top = _top(m, root) if root > 0 else None  # root "world": every tree is the robot
    drop_bodies = [
        b
        for b in spec.bodies
        if keep_top is not None and b.id > 0 and m.body_parentid[b.id] == 0 and b.id != keep_top
    ]
    dropped = {b.id for b in drop_bodies}
    visual_bodies = {
        int(m.geom_bodyid[i])
        for i in range(m.ngeom)
        if urdf and m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0
    }
    drop_geoms = []
    for g in spec.geoms:
        i = g.id
        b = int(m.geom_bodyid[i])
        if b and _top(m, b) in dropped:
            continue  # goes with its body
        if b == 0:
            if not _is_floor(m, i):
                drop_geoms.append(g)
        elif not is_descendant(m, b, root):
            drop_geoms.append(g)  # a mount above the chosen root
        elif b in visual_bodies and not (m.geom_contype[i] == 0 and m.geom_conaffinity[i] == 0):
            drop_geoms.append(g)  # a URDF link's collision copy of what it shows
    for b in drop_bodies:
        spec.delete(b)
    for g in drop_geoms:
        spec.delete(g)


# --------------------------------------------------------------------------- loading


def _record(robot_or_record) -> dict:
    rec = dict(robot_or_record)
    if "path" not in rec:
        raise ValueError(f"robot record needs a 'path'; got keys {sorted(rec)}")
    return rec


def load_robot(
    path_or_name: str | Path | dict = "widowx200",
    joints=None,
    root_body: str | None = None,
    ee: str | None = None,
    travelling: str | None = None,
    scene_box=None,
    cameras=None,
    box_check: bool = True,
    *,
    joint_names=None,
    ee_site: str | None = None,
    travelling_from: str | None = None,
) -> Robot:
    """Loads a robot from an MJCF or URDF file (or a shipped scene's name, or the record a
    dataset's meta.json or a checkpoint holds: `Robot.source`).

    joints: names (or "a,b,c") of the moved joints; root_body: the robot's tree root; ee: an
    end-effector site or body; travelling: the body whose subtree are the travelling links;
    scene_box: a SceneBox, ((x,y,z)min, (x,y,z)max), {"min", "max"} or "x0,y0,z0,x1,y1,z1";
    cameras: None (the file's, else the paper's rig), "file", "rig", a cameras JSON path or a
    list of cameras. Bad input is a ValueError or FileNotFoundError naming the problem.
    (joint_names, ee_site and travelling_from are the older names of joints, ee and
    travelling.)"""
    joints = joint_names if joints is None else joints
    ee = ee_site if ee is None else ee
    travelling = travelling_from if travelling is None else travelling
    expect = None
    if isinstance(path_or_name, dict):
        rec = _record(path_or_name)
        path_or_name = rec["path"]
        joints = rec.get("joints") if joints is None else joints
        root_body = rec.get("root_body") if root_body is None else root_body
        ee = rec.get("ee") if ee is None else ee
        travelling = rec.get("travelling") if travelling is None else travelling
        scene_box = rec.get("scene_box") if scene_box is None else scene_box
        cameras = rec.get("cameras") if cameras is None else cameras
        expect = rec
    if isinstance(joints, str):
        joints = [j.strip() for j in joints.split(",") if j.strip()]
    path = resolve_scene(path_or_name)
    spec, urdf = read_spec(path)
    m0 = _compile(spec, path)
    if joints is None and _custom_text(m0, "vsm_joints"):
        joints = _custom_text(m0, "vsm_joints").split()
    root, jids = _choose_tree(m0, None if joints is None else list(joints), root_body, path)
    joint_names = [m0.joint(j).name for j in jids]
    bad = [
        f"{m0.geom(g).name or g} ({TYPE_NAMES.get(int(m0.geom_type[g]), '?')})"
        for g in range(m0.ngeom)
        if m0.geom_bodyid[g] != 0
        and is_descendant(m0, int(m0.geom_bodyid[g]), root)
        and _visible(m0, g)
        and int(m0.geom_type[g]) not in SUPPORTED_TYPES
    ]
    if bad:
        raise ValueError(f"robot geoms {bad} of {path}: no exact geometry for these types")
    file_box = _custom_numeric(m0, "vsm_scene_box")
    has_floor = any(_is_floor(m0, g) for g in range(m0.ngeom))

    root_el = next(b for b in spec.bodies if b.id == root)  # tracks the root through edits
    _prune(spec, m0, root, urdf)
    if not len(spec.materials):
        spec.add_material(name="vsm_default")  # MJX's ray casting indexes materials
    m1 = _compile(spec, path)
    ee, ee_label, m1 = _end_effector(spec, m1, root_el.id, ee, path)
    robot = _make_robot(m1, spec, joint_names, root_el.id, ee, travelling, path)
    lower, upper = robot.lower, robot.upper
    poses = _box_poses(robot)
    floor_z = (
        max(float(m1.geom_pos[g][2]) for g in range(m1.ngeom) if _is_floor(m1, g))
        if has_floor
        else float(np.floor(_fixed_bottom(robot, poses) * 1e4) / 1e4)  # 0.1 mm below the base
    )
    if scene_box is not None:
        box, box_from = SceneBox.of(scene_box), "given"
    elif file_box is not None:
        box, box_from = SceneBox.of(file_box), "file"
    else:
        box, box_from = _derived_box(robot, poses, floor_z), "derived"
    if not has_floor:
        size = 4.0 * box.longest_side
        spec.worldbody.add_geom(
            name=FLOOR_NAME,
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[size, size, 0.1],
            pos=[box.center[0], box.center[1], floor_z],
            contype=0,
            conaffinity=0,
            rgba=[0.8, 0.8, 0.8, 1],
        )
    rig, cam_source = _cameras(spec, m1, cameras, box, path)
    model = _compile(spec, path)
    robot = _make_robot(
        model,
        spec,
        joint_names,
        root_el.id,
        ee,
        travelling,
        path,
        scene_box=box,
        floor_z=floor_z,
        camera_names=rig,
    )
    robot.source.update(
        {
            "path": str(path_or_name),
            "joints": list(joint_names),
            "lower": [float(v) for v in lower],
            "upper": [float(v) for v in upper],
            "root_body": robot.body_name(robot.root_body),
            "ee": ee_label,
            "travelling": robot.body_name(robot.travelling_body),
            "scene_box": box.to_dict(),
            "scene_box_from": box_from,
            "floor_z": floor_z,
            "cameras": cam_source,
        }
    )
    if expect is not None:
        _check_record(robot, expect)
    if box_check:
        n_poses = min(64, len(poses))
        frac, below = outside_fraction(robot, poses[:n_poses])
        robot.source["outside_box_fraction"] = frac
        robot.source["below_floor_fraction"] = below
        if frac >= 0.5 and box_from != "derived":
            raise ValueError(
                f"robot larger than the scene box {box.lo}..{box.hi}: {frac:.0%} of its surface "
                f"over {n_poses} sampled poses lies outside it"
            )
    return robot


def _end_effector(spec, m, root: int, ee, path) -> tuple[str, str, mujoco.MjModel]:
    """(end-effector site name, what to record, model): a named site; a named or derived
    body's first site, or a site added at its origin."""
    if ee is not None and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, ee) >= 0:
        return ee, ee, m
    if ee is not None:
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ee)
        if body < 0:
            raise ValueError(f"end effector {ee!r} is neither a site nor a body of {path}")
        if not is_descendant(m, body, root):
            raise ValueError(f"end effector {ee!r} is not part of the robot")
    else:
        body = _default_ee_body(m, root)
        sites = [s for s in range(m.nsite) if m.site_bodyid[s] == body and m.site(s).name]
        if sites:
            return m.site(sites[0]).name, m.site(sites[0]).name, m
    el = next(b for b in spec.bodies if b.id == body)
    el.add_site(name=EE_SITE, size=[0.005, 0, 0], group=5)
    return EE_SITE, m.body(body).name or EE_SITE, _compile(spec, path)


def _derived_box(robot: Robot, poses, floor_z: float) -> SceneBox:
    """The true geometry's bounds over `poses` plus a margin, rounded out to millimetres,
    standing on the floor (nothing below it can be seen)."""
    lo, hi = geometry_bounds(robot, poses)
    margin = max(MIN_BOX_MARGIN, BOX_MARGIN * float(np.max(hi - lo)))
    lo, hi = np.floor((lo - margin) * 1e3) / 1e3, np.ceil((hi + margin) * 1e3) / 1e3
    lo[2] = max(lo[2], floor_z)
    return SceneBox.of((lo, hi))


def _make_robot(model, spec, joint_names, root, ee, travelling, path, **kw) -> Robot:
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names]
    lower, upper = _limits(model, jids, path)
    geom_ids = np.array(
        [
            g
            for g in range(model.ngeom)
            if model.geom_bodyid[g] != 0
            and is_descendant(model, int(model.geom_bodyid[g]), root)
            and _visible(model, g)
        ],
        dtype=np.int64,
    )
    if len(geom_ids) == 0:
        raise ValueError(
            f"the robot of {path} (tree of {model.body(root).name!r}) has no visible geoms"
        )
    geom_body = model.geom_bodyid[geom_ids].astype(np.int64)
    if travelling is None:
        order = sorted(jids, key=lambda j: model.jnt_qposadr[j])
        tb = int(model.jnt_bodyid[order[min(2, len(order) - 1)]])
    else:
        tb = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, travelling)
        if tb < 0:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, travelling)
            if j < 0:
                raise ValueError(
                    f"travelling link {travelling!r} is neither a body nor a joint of {path}"
                )
            tb = int(model.jnt_bodyid[j])
        if not is_descendant(model, tb, root):
            raise ValueError(f"travelling link {travelling!r} is not part of the robot")
    trav = np.array([is_descendant(model, int(b), tb) for b in geom_body])
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ee)
    if sid < 0:
        raise ValueError(f"end-effector site {ee!r} not in {path}")
    if not is_descendant(model, int(model.site_bodyid[sid]), root):
        raise ValueError(f"end-effector site {ee!r} is not part of the robot")
    return Robot(
        model=model,
        path=str(path),
        joint_names=tuple(joint_names),
        qpos_adr=np.array([model.jnt_qposadr[j] for j in jids], dtype=np.int64),
        lower=lower,
        upper=upper,
        geom_ids=geom_ids,
        geom_body=geom_body,
        travelling=trav,
        ee_site=int(sid),
        spec=spec,
        root_body=int(root),
        travelling_body=int(tb),
        **kw,
    )


def _default_ee_body(m: mujoco.MjModel, root: int) -> int:
    """The deepest body of the tree; where several tips are equally deep (fingers), their
    nearest common ancestor."""
    bodies = [b for b in range(1, m.nbody) if is_descendant(m, b, root)]
    deepest = max(_depth(m, b) for b in bodies)
    tips = [b for b in bodies if _depth(m, b) == deepest]
    anc = tips[0]
    while not all(is_descendant(m, t, anc) for t in tips):
        anc = int(m.body_parentid[anc])
    return anc


def _box_poses(robot: Robot) -> np.ndarray:
    """Poses the box is measured over: the joint-limit corners (up to 6 joints) and random."""
    J = robot.num_joints
    rnd = sample_qpos(robot, BOX_POSES, seed=0)
    if J > 6:
        return rnd
    grid = np.stack(np.meshgrid(*[[0.0, 1.0]] * J, indexing="ij"), -1).reshape(-1, J)
    corners = (robot.lower + grid * (robot.upper - robot.lower)).astype(np.float32)
    return np.concatenate([rnd[:64], corners, rnd[64:]])


def _fixed_bottom(robot: Robot, poses) -> float:
    """Lowest point of the robot's part that no moved joint moves (its base), else of the
    whole robot at its reference pose."""
    m = robot.model
    moving = {int(m.jnt_bodyid[j]) for j in range(m.njnt) if m.jnt_qposadr[j] in robot.qpos_adr}
    fixed = [
        k
        for k, b in enumerate(robot.geom_body)
        if not any(is_descendant(m, int(b), mb) for mb in moving)
    ]
    q0 = np.clip(m.qpos0[robot.qpos_adr], robot.lower, robot.upper)[None]
    if fixed:
        part = dataclasses.replace(
            robot,
            geom_ids=robot.geom_ids[fixed],
            geom_body=robot.geom_body[fixed],
            travelling=robot.travelling[fixed],
        )
        return float(geometry_bounds(part, q0)[0, 2])
    return float(geometry_bounds(robot, q0)[0, 2])


def _cameras(spec, m, cameras, box, path) -> tuple[tuple[str, ...], object]:
    """Adds the rig's cameras to the spec where needed; (their names, what to record)."""
    fixed, moving = camlib.world_fixed_cameras(m)
    taken = {m.cam(c).name for c in range(m.ncam)}
    if cameras is None:
        cameras = "file" if fixed else "rig"
    if cameras == "file":
        if not fixed:
            raise ValueError(
                f"{path} has no world-fixed camera (cameras on moving bodies: {moving})"
            )
        if moving:
            warnings.warn(
                f"cameras {moving} of {path} move with the robot and are not used", stacklevel=3
            )
        return tuple(fixed), "file"
    if cameras == "rig":
        cams = camlib.paper_rig(box)
        source = "rig"
    else:
        if isinstance(cameras, (str, Path)):
            cams = camlib.load_cameras_json(cameras)
        else:
            cams = camlib.cameras_from_dicts(list(cameras))
        source = [c.to_dict() for c in cams]
    names = []
    for c in cams:
        name = c.name if c.name not in taken else f"vsm_{c.name}"
        camlib.add_camera(spec, dataclasses.replace(c, name=name))
        names.append(name)
    return tuple(names), source


def _check_record(robot: Robot, rec: dict) -> None:
    """A recorded robot (a dataset's or a checkpoint's) must load as it was recorded."""
    for k in ("lower", "upper"):
        if k in rec and not np.allclose(np.asarray(rec[k]), robot.source[k], atol=1e-6):
            raise ValueError(
                f"robot {rec['path']!r} no longer matches its record: joint {k} limits "
                f"{robot.source[k]} vs recorded {rec[k]}"
            )


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def clipping_message(robot: Robot) -> str | None:
    """What observations of the robot lose to its scene box (None when nothing to speak of)."""
    frac = robot.source.get("outside_box_fraction", 0.0)
    if frac <= 1e-3:
        return None
    box = robot.scene_box
    return (
        f"{frac:.1%} of the surface of {Path(robot.path).name} "
        f"({robot.source.get('below_floor_fraction', 0.0):.1%} below the floor; over sampled "
        f"poses) lies outside its {robot.source.get('scene_box_from', '')} scene box "
        f"{_fmt(box.lo)}..{_fmt(box.hi)} m and is clipped from every observation"
    )


def outside_fraction(robot: Robot, poses, n: int = 4000, seed: int = 0) -> tuple[float, float]:
    """(fraction of the robot's surface area outside its scene box, fraction below the
    floor), over `poses`: what observations clip away. Counted on the geoms' own surfaces."""
    rng = np.random.default_rng(seed)
    box = robot.scene_box
    out, below = [], []
    for q in np.asarray(poses).reshape(-1, robot.num_joints):
        p = raw_surface_samples(robot, q, n, rng)[0]
        out.append(1.0 - float(box.contains(p).mean()))
        below.append(float((p[:, 2] < robot.floor_z).mean()))
    return float(np.mean(out)), float(np.mean(below))


def robot_record(robot: Robot) -> dict:
    """What meta.json and checkpoints record of the robot, enough for `load_robot` to
    rebuild it: path, joints, limits, root, end effector, travelling links, scene box,
    floor and cameras."""
    return json.loads(json.dumps(robot.source))


def robot_cameras(robot: Robot, width: int, height: int) -> tuple:
    """The robot's rig at a resolution."""
    return camlib.cameras_from_model(robot.model, width, height, names=robot.camera_names)


_ROBOTS: dict = {}


def get_robot(robot_or_scene) -> Robot:
    """A Robot, loading a scene name, path or record once per process (so what is compiled
    for it, such as its observers, stays compiled)."""
    if isinstance(robot_or_scene, Robot):
        return robot_or_scene
    key = json.dumps(robot_or_scene, sort_keys=True, default=str)
    if key not in _ROBOTS:
        _ROBOTS[key] = load_robot(robot_or_scene)
    return _ROBOTS[key]
