"""Damage scenarios: what happened to a robot, and the body and joint angles it then has.

- `BrokenMotor(joint, angle_rad)`: one moved joint stays at one angle whatever is commanded
  (the paper: 90 degrees); the body is the robot's own.
- `ExtendedLink(length, radius)`: a stick on the end-effector link (the paper's topology
  change). Its body is built from the robot's own file with MjSpec: a capsule from the
  end-effector site outwards, on any robot.
- `Intact()`: the control.

`scenario.body(robot)` is the robot the cameras then see; `scenario.actual(robot, commands)`
the joint angles it really reaches.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import os
import tempfile
from pathlib import Path
from typing import ClassVar

import mujoco
import numpy as np

from vsm_jax.robot import description as R

KINDS = ("broken-motor", "topology-change", "none")
SCENARIOS = ("broken-motor", "extended-link", "intact")


@functools.cache
def scene_robot(scene: str | None = None) -> R.Robot:
    """One loaded Robot per scene name or path (cached: MJX and jit caches are keyed on it);
    None: the robot layer's default robot."""
    return R.load_robot() if scene is None else R.load_robot(scene)


@dataclasses.dataclass(frozen=True)
class Intact:
    """The undamaged robot (the control)."""

    kind: ClassVar[str] = "none"

    def validate(self, robot: R.Robot) -> None:
        pass

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        return R.check_qpos(robot, commands, "commands")

    def body(self, robot: R.Robot) -> R.Robot:
        return robot


@dataclasses.dataclass(frozen=True)
class BrokenMotor:
    """Joint `joint` stays at `angle_rad` whatever is commanded (the paper: 90 degrees);
    metres for a slide joint."""

    joint: str
    angle_rad: float
    kind: ClassVar[str] = "broken-motor"

    def validate(self, robot: R.Robot) -> int:
        if self.joint not in robot.joint_names:
            raise ValueError(
                f"unknown joint {self.joint!r}; the moved joints are {robot.joint_names}"
            )
        j = robot.joint_names.index(self.joint)
        a = float(self.angle_rad)
        if not math.isfinite(a) or not (robot.lower[j] - 1e-6 <= a <= robot.upper[j] + 1e-6):
            sc, u = robot.display_scale[j], robot.display_units[j]
            raise ValueError(
                f"stuck {'position' if u == 'mm' else 'angle'} {a * sc:.1f} {u} of {self.joint!r} "
                f"is outside its limits [{robot.lower[j] * sc:.1f}, {robot.upper[j] * sc:.1f}] {u}"
            )
        return j

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        j = self.validate(robot)
        q = R.check_qpos(robot, commands, "commands").copy()
        q[..., j] = self.angle_rad
        return q

    def body(self, robot: R.Robot) -> R.Robot:
        return robot


@dataclasses.dataclass(frozen=True)
class ExtendedLink:
    """A stick (capsule) on the end-effector link: from the end-effector site, `length`
    metres outwards (away from the link's origin), `radius` metres thick."""

    length: float = 0.1  # the stick's length in metres (the paper's 3D-printed one: 10 cm)
    radius: float = 0.008  # the stick's radius in metres
    kind: ClassVar[str] = "topology-change"

    def validate(self, robot: R.Robot) -> None:
        for name, v in (("length", self.length), ("radius", self.radius)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(
                    f"extended link: {name} must be a positive number of metres; got {v}"
                )
        _travelling_joint(robot)  # the extended body keeps the robot's travelling links

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        return R.check_qpos(robot, commands, "commands")

    def body(self, robot: R.Robot) -> R.Robot:
        self.validate(robot)
        return _extended(robot, self)


Scenario = Intact | BrokenMotor | ExtendedLink


def make_scenario(
    name: str,
    joint: str | None = None,
    angle_deg: float | None = None,
    robot: R.Robot | None = None,
    **extended,
) -> Scenario:
    """Scenario from its command-line name ("broken-motor", "extended-link", "intact"),
    checked against `robot` (default: the default robot). `angle_deg`: degrees, millimetres
    for a slide joint. `extended`: ExtendedLink fields."""
    robot = robot if robot is not None else scene_robot()
    if name == "broken-motor":
        if joint is None or angle_deg is None:
            raise ValueError("broken-motor needs a joint name and a stuck angle")
        # an unknown joint keeps its number; BrokenMotor.validate names the problem below
        names = robot.joint_names
        sc = robot.display_scale[names.index(joint)] if joint in names else 1.0
        s = BrokenMotor(joint, float(angle_deg) / float(sc))
    elif name == "extended-link":
        s = ExtendedLink(**extended)
    elif name == "intact":
        s = Intact()
    else:
        raise ValueError(f"unknown scenario {name!r}; choose broken-motor, extended-link or intact")
    s.validate(robot)
    return s


# --------------------------------------------------------------------------- the extended body


def stick_segment(robot: R.Robot) -> tuple[str, np.ndarray, np.ndarray]:
    """(body name, start (3,), unit direction (3,)) of the stick in the end-effector link's
    frame: from the end-effector site away from the link's origin (a site at the origin:
    along the link's offset from its parent; a link at its parent's origin: its z axis)."""
    m = robot.model
    sid = robot.ee_site
    body = int(m.site_bodyid[sid])
    start = np.asarray(m.site_pos[sid], np.float64)
    d = start.copy()
    if np.linalg.norm(d) < 1e-6:
        q = np.asarray(m.body_quat[body], np.float64)
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, q)
        d = rot.reshape(3, 3).T @ np.asarray(m.body_pos[body], np.float64)  # into the body's frame
    if np.linalg.norm(d) < 1e-6:
        d = np.array([0.0, 0.0, 1.0])
    return m.body(body).name, start, d / np.linalg.norm(d)


def extended_spec(robot: R.Robot, link: ExtendedLink) -> mujoco.MjSpec:
    """The robot's own file with the stick added to its link (MjSpec): one capsule geom
    named "stick", render/ray only like the robot's geoms."""
    spec = mujoco.MjSpec.from_file(robot.path)
    name, start, d = stick_segment(robot)
    end = start + link.length * d
    kw = {"material": "accent"} if any(m.name == "accent" for m in spec.materials) else {}
    spec.body(name).add_geom(
        name="stick",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=[*start, *end],
        size=[link.radius, 0, 0],
        contype=0,
        conaffinity=0,
        **kw,
    )
    # asset directories made absolute: the generated file lives elsewhere
    here = Path(spec.modelfiledir or Path(robot.path).parent)
    for attr in ("meshdir", "texturedir"):
        setattr(spec, attr, str((here / getattr(spec, attr)).resolve()))
    return spec


_EXTENDED: dict = {}


def _extended(robot: R.Robot, link: ExtendedLink) -> R.Robot:
    """The extended body as a Robot with the same moved joints, end effector and travelling
    links, loaded from the generated MJCF (one per robot and stick)."""
    key = (id(robot), link)
    hit = _EXTENDED.get(key)
    if hit is not None and hit[0] is robot:
        return hit[1]
    try:
        xml = extended_spec(robot, link).to_xml()
    except Exception as e:  # MjSpec raises its own errors for files it cannot write back
        raise ValueError(f"could not add a stick to {robot.path}: {e}") from e
    digest = hashlib.sha1(xml.encode()).hexdigest()[:12]
    out = (
        Path(tempfile.gettempdir())
        / "vsm_jax_scenes"
        / f"{Path(robot.path).stem}-extended-{digest}.xml"
    )
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(xml)
        os.replace(tmp, out)
    ext = R.load_robot(
        out,
        joint_names=robot.joint_names,
        ee_site=robot.model.site(robot.ee_site).name,
        travelling_from=_travelling_joint(robot),
    )
    _EXTENDED[key] = (robot, ext)
    return ext


def _travelling_joint(robot: R.Robot) -> str:
    """The moved joint whose body and descendants carry the robot's travelling geoms."""
    m = robot.model
    for name in robot.joint_names:
        root = int(m.jnt_bodyid[m.joint(name).id])
        mask = np.array([_descends(m, int(b), root) for b in robot.geom_body])
        if np.array_equal(mask, robot.travelling):
            return name
    raise ValueError(f"no moved joint of {robot.path} carries exactly its travelling links")


def _descends(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(m.body_parentid[body])
    return root == 0
