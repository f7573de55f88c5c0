"""Targets, the obstacle and the simulator-side verification of planners' answers.

Everything here is ground truth (MuJoCo and the exact geometry), never the self-model: the
planners are judged by these functions. Lengths in metres, angles in radians.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mujoco
import numpy as np

from vsm_jax.robot.description import (
    Robot,
    _is_descendant,
    add_probe_sphere,
    ee_axis,
    ee_position,
    forward,
    full_qpos,
    gt_sdf_numpy,
    mujoco_sphere_distance,
    sample_qpos,
)

# The paper's "4 cm sphere": we read 4 cm as the diameter, so the radius is 2 cm.
SPHERE_RADIUS = 0.02
# Task 3's 20 cm cube "40 cm above the base": its bottom face at z = 0.40 m, centred over the
# shoulder line 10 cm in front of the waist axis. At home (all zeros) the arm tops out at
# z = 0.34 m below it; the cube blocks reaching up and over the top of the arm.
CUBE_CENTER = (0.10, 0.0, 0.50)
CUBE_HALF_SIZE = 0.10
TOUCH_TOL = 0.005  # a sphere counts as touched when the true gap is at most 5 mm
# Physical contact (MuJoCo): the touching link's signed distance to the sphere within +-3 mm
# and no other part of the body inside the sphere by more than 1 mm.
CONTACT_TOL = 0.003
PENETRATION_TOL = 0.001
# The cube relative to the robot's workspace (shoulder pivot, reach R): centre
# pivot + (0.1805 R, 0, 0.7034 R), half size 0.1805 R, rounded to mm; on the WidowX 200
# (R = 0.554 m, pivot z = 0.110 m) these are the paper's constants above.
CUBE_WORKSPACE = (0.1805, 0.7034, 0.1805)


@dataclasses.dataclass(frozen=True)
class Cube:
    """An axis-aligned cube obstacle (metres)."""

    center: tuple[float, float, float] = CUBE_CENTER
    half_size: float = CUBE_HALF_SIZE

    def to_json(self) -> dict:
        return {
            "type": "box",
            "center": [float(c) for c in self.center],
            "half_size": float(self.half_size),
        }


def workspace_cube(robot: Robot) -> Cube:
    """Task 3's obstacle placed relative to the robot's workspace (`CUBE_WORKSPACE`): above
    the shoulder, in front of the base along x, sized by the arm's reach."""
    pivot, reach, _ = _reach(robot)
    ax, az, h = CUBE_WORKSPACE
    centre = np.round([pivot[0] + ax * reach, pivot[1], pivot[2] + az * reach], 3)
    return Cube(tuple(float(c) for c in centre), float(np.round(h * reach, 3)))


def home_qpos(robot: Robot) -> np.ndarray:
    """The home pose: all moved joints at zero (inside every joint's limits)."""
    return np.clip(np.zeros(robot.num_joints, np.float32), robot.lower, robot.upper)


def cube_surface_points(cube: Cube, per_edge: int = 7) -> np.ndarray:
    """A regular grid on the cube's six faces (per_edge x per_edge each, shared edges once),
    (P, 3) metres. per_edge = 7 gives 218 points 3.3 cm apart; tau absorbs the gaps."""
    t = np.linspace(-1.0, 1.0, per_edge)
    g = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    g = g[np.any(np.abs(g) == 1.0, axis=-1)]  # keep the boundary of the cube only
    return (np.asarray(cube.center) + cube.half_size * g).astype(np.float32)


def sphere_surface_points(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (Fibonacci sphere), (n, 3)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1).astype(np.float32)


# --------------------------------------------------------------------------- target checks

_REACH_CACHE: dict = {}


def _reach(robot: Robot) -> tuple[np.ndarray, float, np.ndarray]:
    """(shoulder pivot, max reach from it, poses used to test 'inside the robot')."""
    if id(robot) not in _REACH_CACHE:
        q = sample_qpos(robot, 4096, seed=12345)
        d = forward(robot, np.zeros(robot.num_joints))
        pivot = d.xpos[
            robot.model.jnt_bodyid[
                mujoco.mj_name2id(
                    robot.model,
                    mujoco.mjtObj.mjOBJ_JOINT,
                    robot.joint_names[min(1, robot.num_joints - 1)],  # the shoulder
                )
            ]
        ].copy()
        reach = float(np.max(np.linalg.norm(ee_position(robot, q) - pivot, axis=-1)))
        _REACH_CACHE[id(robot)] = (pivot, reach + 0.04, q[:128])  # 4 cm for the gripper's corners
    return _REACH_CACHE[id(robot)]


def check_target(
    robot: Robot, center, radius: float = SPHERE_RADIUS, name: str = "target"
) -> np.ndarray:
    """Validates a sphere centre (3,) metres; returns it as float32 or raises ValueError for
    NaN, a sphere out of the arm's reach, or one inside the robot's fixed body."""
    c = np.asarray(center, dtype=np.float64)
    if c.shape != (3,):
        raise ValueError(f"{name} must be a sphere centre of shape (3,) in metres; got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError(f"{name} {c.tolist()} contains NaN or infinite coordinates")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"sphere radius must be positive metres; got {radius}")
    pivot, reach, poses = _reach(robot)
    gap = float(np.linalg.norm(c - pivot)) - radius - reach
    if gap > 0:
        raise ValueError(
            f"{name} {c.round(3).tolist()} is unreachable: {gap:.3f} m beyond the arm's "
            f"reach ({reach:.3f} m from the shoulder at {pivot.round(3).tolist()})"
        )
    # Inside the robot: the sphere's centre is inside the body whatever the pose (the base
    # and the shoulder, which no joint moves out of the way).
    sd = np.array([gt_sdf_numpy(robot, c[None].astype(np.float32), q)[0] for q in poses[:32]])
    if np.max(sd) < 0:
        raise ValueError(
            f"{name} {c.round(3).tolist()} is inside the robot's fixed body "
            f"(signed distance {np.max(sd):.3f} m in every pose)"
        )
    return c.astype(np.float32)


def check_in_domain(center, radius: float, box, name: str = "target") -> None:
    """A sphere must lie inside the self-model's domain (the scene box it was trained on,
    metres): outside it the field is an extrapolation no camera ever constrained."""
    lo, hi = np.asarray(box[0], np.float64), np.asarray(box[1], np.float64)
    c = np.asarray(center, np.float64)
    if np.any(c - radius < lo - 1e-6) or np.any(c + radius > hi + 1e-6):
        raise ValueError(
            f"{name} {np.round(c, 3).tolist()} (radius {radius:g} m) is outside the self-model's "
            f"domain, the scene box {np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()} m"
        )


def sample_targets(
    robot: Robot,
    n: int,
    seed: int = 0,
    radius: float = SPHERE_RADIUS,
    cube: Cube | None = None,
    home_clearance: float = 0.01,
    box=None,
) -> tuple[np.ndarray, np.ndarray]:
    """n sphere centres the end effector can touch: a random pose's end effector pushed out
    by one radius along the direction it points (`ee_axis`). Re-sampled when the home pose
    already touches the sphere, when the sphere would cut into the rest of the arm in that pose or dip below the
    floor, (with `cube`) when it or its pose collides with the cube, and (with `box`, a
    self-model's scene box) when the sphere leaves the model's domain. Returns (centres
    (n, 3), the poses that touch them (n, J))."""
    rng = np.random.default_rng(seed)
    home = home_qpos(robot)
    out_c, out_q = [], []
    d = mujoco.MjData(robot.model)
    tries = 0
    pointing = ee_axis(robot)
    # a site inside the end effector's own geometry (e.g. at a wrist joint's centre): the
    # sphere starts that much further out, measured once in the home pose
    forward(robot, home, d)
    inside = -mujoco_sphere_distance(robot, home, d.site_xpos[robot.ee_site].copy(), 1e-4) - 1e-4
    standoff = radius + (inside + 1e-3 if inside > 1e-3 else 0.0)
    while len(out_c) < n:
        tries += 1
        if tries > 2000 * n:  # e.g. a body part beyond the end effector fills every sphere
            raise ValueError(
                f"found only {len(out_c)} of {n} sphere targets in {tries - 1} random poses of "
                f"{Path(robot.path).name}: pass --targets FILE.json (e.g. those sampled on the "
                "intact robot)"
            )
        q = sample_qpos(robot, 1, rng)[0]
        forward(robot, q, d)
        axis = d.site_xmat[robot.ee_site].reshape(3, 3) @ pointing
        c = d.site_xpos[robot.ee_site] + standoff * axis
        if c[2] < radius:  # below the floor
            continue
        if box is not None and (
            np.any(c - radius < np.asarray(box[0])) or np.any(c + radius > np.asarray(box[1]))
        ):
            continue
        if mujoco_sphere_distance(robot, home, c, radius) <= home_clearance:
            continue
        if mujoco_sphere_distance(robot, q, c, radius) < -1e-3:
            continue
        if cube is not None and (
            box_sphere_gap(cube, c, radius) < 0.02 or mujoco_box_distance(robot, q, cube) < 0.02
        ):
            continue
        out_c.append(c.astype(np.float32))
        out_q.append(q)
    return np.stack(out_c), np.stack(out_q)


# --------------------------------------------------------------------------- ground truth


def box_sphere_gap(cube: Cube, center, radius: float) -> float:
    """Exact distance between the cube and a sphere (negative only as far as 'inside')."""
    p = np.abs(np.asarray(center) - np.asarray(cube.center)) - cube.half_size
    return float(np.linalg.norm(np.maximum(p, 0)) + min(p.max(), 0.0) - radius)


_BOX_CACHE: dict = {}


def add_probe_box(robot: Robot, cube: Cube) -> tuple[mujoco.MjModel, int]:
    """A copy of the robot's model with the cube as a static box geom (through MjSpec)."""
    key = (id(robot), cube)
    if key not in _BOX_CACHE:
        spec = robot.spec.copy()  # the observation scene: its geom ids are the robot's
        body = spec.worldbody.add_body(name="_obstacle", pos=list(cube.center))
        body.add_geom(
            name="_obstacle_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[cube.half_size] * 3,
            contype=0,
            conaffinity=0,
            rgba=[0.2, 0.5, 0.9, 0.4],
        )
        m = spec.compile()
        _BOX_CACHE[key] = (m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "_obstacle_geom"))
    return _BOX_CACHE[key]


def mujoco_box_distance(robot: Robot, q, cube: Cube, data: mujoco.MjData | None = None) -> float:
    """MuJoCo's closest distance (mj_geomDistance) between the posed robot and the cube;
    negative when they interpenetrate."""
    m, box = add_probe_box(robot, cube)
    d = data if data is not None else mujoco.MjData(m)
    d.qpos[:] = full_qpos(robot, q)
    mujoco.mj_kinematics(m, d)
    fromto = np.zeros(6)
    return float(
        min(mujoco.mj_geomDistance(m, d, int(g), box, 10.0, fromto) for g in robot.geom_ids)
    )


def densify(path, max_step: float = np.deg2rad(0.5)) -> np.ndarray:
    """Joint-space waypoints (K, J) -> the straight segments between them sampled so that no
    joint moves more than max_step radians between consecutive states."""
    path = np.asarray(path, np.float64)
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        k = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_step)))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + t * (b - a))
    return np.concatenate(out)


def verify_trajectory(robot: Robot, path, cube: Cube, max_step: float = np.deg2rad(0.5)) -> dict:
    """Plays a joint-space path back finely (0.5 deg steps) in MuJoCo and returns the
    closest approach to the cube and whether it ever touches it."""
    m, _ = add_probe_box(robot, cube)
    d = mujoco.MjData(m)
    dense = densify(path, max_step)
    dist = np.array([mujoco_box_distance(robot, q, cube, d) for q in dense])
    return {
        "min_clearance": float(dist.min()),
        "collision_free": bool(dist.min() > 0.0),
        "num_states": int(len(dense)),
    }


# --------------------------------------------------------------------------- physical contact


@dataclasses.dataclass(frozen=True)
class Links:
    """The robot's links for contact: one per body that holds geoms. `link_of` (G,) maps each
    robot geom (in `robot.geom_ids` order) to a link; `ee` is the end-effector link: the
    site's body and the bodies below it (a gripper's fingers belong to it)."""

    names: tuple[str, ...]
    link_of: np.ndarray  # int (G,)
    ee_geoms: np.ndarray  # bool (G,)


def robot_links(robot: Robot) -> Links:
    m = robot.model
    bodies = sorted(set(int(b) for b in robot.geom_body))
    index = {b: i for i, b in enumerate(bodies)}
    ee_body = int(m.site_bodyid[robot.ee_site])
    return Links(
        names=tuple(m.body(b).name for b in bodies),
        link_of=np.array([index[int(b)] for b in robot.geom_body], np.int64),
        ee_geoms=np.array([_is_descendant(m, int(b), ee_body) for b in robot.geom_body]),
    )


_CONTACT_PROBES: dict = {}


def geom_sphere_distances(robot: Robot, q, center, radius: float = SPHERE_RADIUS) -> np.ndarray:
    """MuJoCo's signed distance (mj_geomDistance) from each robot geom to the sphere (G,),
    metres, negative when they interpenetrate (by the penetration depth)."""
    key = (id(robot), float(radius))
    if key not in _CONTACT_PROBES or _CONTACT_PROBES[key][0] is not robot:
        m, probe = add_probe_sphere(robot, radius)
        _CONTACT_PROBES[key] = (robot, m, probe, mujoco.MjData(m))
    _, m, probe, d = _CONTACT_PROBES[key]
    d.qpos[:] = full_qpos(robot, np.asarray(q, np.float64))
    d.mocap_pos[0] = np.asarray(center, np.float64)
    mujoco.mj_kinematics(m, d)
    fromto = np.zeros(6)
    return np.array(
        [mujoco.mj_geomDistance(m, d, int(g), probe, 10.0, fromto) for g in robot.geom_ids]
    )


def contact_measure(
    robot: Robot, q, center, radius: float = SPHERE_RADIUS, link: str = "any", links=None
) -> dict:
    """Physical contact of a pose with the sphere, measured in MuJoCo. `link`: "any" (Task 1:
    the link closest to the sphere is the one touching) or "ee" (Task 2: the end-effector
    link). Returns link (its name), link_distance (its signed distance to the sphere),
    others_distance (the smallest signed distance of every other link; +inf if none) and
    contact: |link_distance| <= 3 mm and others_distance >= -1 mm."""
    if link not in ("any", "ee"):
        raise ValueError(f"link must be 'any' or 'ee'; got {link!r}")
    links = links or robot_links(robot)
    d = geom_sphere_distances(robot, q, center, radius)
    per_link = np.full(len(links.names), np.inf)
    np.minimum.at(per_link, links.link_of, d)
    if link == "ee":
        mine = links.ee_geoms
        name = links.names[int(links.link_of[np.argmax(mine)])]
    else:
        k = int(np.argmin(per_link))
        mine = links.link_of == k
        name = links.names[k]
    link_d = float(d[mine].min())
    others = float(d[~mine].min()) if (~mine).any() else float("inf")
    return {
        "link": name,
        "link_distance": link_d,
        "others_distance": others,
        "contact": bool(abs(link_d) <= CONTACT_TOL and others >= -PENETRATION_TOL),
    }


def contact_summary(measures: list[dict]) -> dict:
    """Median and 90th percentile over targets of |link distance| (the contact error) and of
    the other links' penetration depth max(0, -others_distance), with the contact rate."""
    ld = np.array([m["link_distance"] for m in measures], np.float64)
    pen = np.maximum(0.0, -np.array([m["others_distance"] for m in measures], np.float64))
    return {
        "link_distance_median_m": float(np.median(ld)),
        "link_abs_distance_median_m": float(np.median(np.abs(ld))),
        "link_abs_distance_p90_m": float(np.percentile(np.abs(ld), 90)),
        "others_penetration_median_m": float(np.median(pen)),
        "others_penetration_p90_m": float(np.percentile(pen, 90)),
        "contact_rate": float(np.mean([m["contact"] for m in measures])),
        "contact_tolerance_m": CONTACT_TOL,
        "penetration_tolerance_m": PENETRATION_TOL,
    }


def true_sphere_distance(robot: Robot, q, center, radius: float = SPHERE_RADIUS) -> float:
    """True closest distance between the posed robot and the sphere (MuJoCo)."""
    return mujoco_sphere_distance(robot, np.asarray(q, np.float64), np.asarray(center), radius)


def true_ee_distance(robot: Robot, q, center, radius: float = SPHERE_RADIUS) -> float:
    """True distance from the end-effector site (MuJoCo FK) to the sphere's surface."""
    return float(np.linalg.norm(ee_position(robot, q) - np.asarray(center)) - radius)
