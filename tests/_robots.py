"""Small robot files the tests write themselves (nothing downloaded): a six-joint arm whose
links are STL meshes written by trimesh plus a cylinder ring and an ellipsoid, standing in a
scene with a free-body prop and a table-top box; a URDF of two mesh links; and a 3-joint arm of
primitives (`ARM3`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

LINKS = {  # link mesh: (maker, translation of the mesh in its link frame)
    "base": (
        lambda: trimesh.creation.cylinder(radius=0.06, height=0.05, sections=12),
        (0, 0, 0.025),
    ),
    "l1": (lambda: trimesh.creation.box(extents=(0.06, 0.06, 0.12)), (0, 0, 0.06)),
    "l2": (lambda: trimesh.creation.box(extents=(0.04, 0.05, 0.20)), (0, 0, 0.10)),
    "l3": (lambda: trimesh.creation.capsule(height=0.12, radius=0.02, count=[8, 6]), (0, 0, 0.08)),
    "l4": (lambda: trimesh.creation.box(extents=(0.03, 0.04, 0.06)), (0, 0, 0.03)),
}


def l_prism(w: float = 0.04, t: float = 0.02, h: float = 0.03) -> trimesh.Trimesh:
    """A closed, non-convex L-shaped prism: {0<x<2w, 0<y<t} U {0<x<t, 0<y<2w}, 0<z<h."""
    poly = np.array([[0, 0], [2 * w, 0], [2 * w, t], [t, t], [t, 2 * w], [0, 2 * w]], float)
    v = np.concatenate([np.c_[poly, np.zeros(6)], np.c_[poly, np.full(6, h)]])
    tris = [(0, 2, 1), (0, 3, 2), (0, 4, 3), (0, 5, 4)]  # bottom, seen from below
    faces = tris + [(a + 6, c + 6, b + 6) for a, b, c in tris]
    for i in range(6):
        j = (i + 1) % 6
        faces += [(i, j, j + 6), (i, j + 6, i + 6)]
    mesh = trimesh.Trimesh(v, np.array(faces), process=False)
    mesh.fix_normals()
    return mesh


def write_meshes(folder: Path) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, (make, shift) in LINKS.items():
        mesh = make()
        mesh.apply_translation(shift)
        mesh.export(folder / f"{name}.stl")
        out[name] = folder / f"{name}.stl"
    l_prism().export(folder / "finger.stl")
    out["finger"] = folder / "finger.stl"
    return out


ARM = """
<mujoco model="stl_arm">
  <compiler angle="degree" meshdir="meshes"/>
  <asset>
    <mesh name="base" file="base.stl"/> <mesh name="l1" file="l1.stl"/>
    <mesh name="l2" file="l2.stl"/> <mesh name="l3" file="l3.stl"/>
    <mesh name="l4" file="l4.stl"/> <mesh name="finger" file="finger.stl"/>
  </asset>
  <worldbody>
    {world}
    <body name="base">
      <geom type="mesh" mesh="base"/>
      <body name="link1" pos="0 0 0.05">
        <joint name="j1" type="hinge" axis="0 0 1"/>
        <geom type="mesh" mesh="l1"/>
        <geom name="ring" type="cylinder" size="0.035 0.01" pos="0 0 0.12" euler="90 0 0"/>
        <body name="link2" pos="0 0 0.12">
          <joint name="j2" type="hinge" axis="0 1 0" range="-90 90"/>
          <geom type="mesh" mesh="l2"/>
          <body name="link3" pos="0 0 0.2">
            <joint name="j3" type="hinge" axis="0 1 0" range="-120 120"/>
            <geom type="mesh" mesh="l3"/>
            <body name="link4" pos="0 0 0.16">
              <joint name="j4" type="hinge" axis="0 0 1" range="-180 180"/>
              <joint name="j5" type="hinge" axis="1 0 0" range="-90 90"/>
              <geom type="mesh" mesh="l4"/>
              <geom name="knob" type="ellipsoid" size="0.025 0.018 0.012" pos="0 0 0.07"/>
              <body name="finger" pos="0 0 0.06">
                <joint name="j6" type="slide" axis="1 0 0" range="-0.02 0.02"/>
                <geom type="mesh" mesh="finger"/>
                <site name="tip" pos="0 0 0.03"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    {extra}
  </worldbody>
</mujoco>
"""

PROP = """
    <body name="prop" pos="0.3 0.2 0.05">
      <freejoint/>
      <geom type="box" size="0.03 0.03 0.03"/>
    </body>
    <body name="slider" pos="-0.3 0.2 0.05">
      <joint name="slide_x" type="slide" axis="1 0 0" range="-0.1 0.1"/>
      <geom type="sphere" size="0.03"/>
    </body>
"""
TABLE = '<geom name="table" type="box" size="0.1 0.1 0.01" pos="0.4 -0.3 0.01"/>'


def write_arm(folder: Path, world: str = TABLE, extra: str = PROP, name: str = "arm.xml") -> Path:
    """The six-joint STL arm (j1 unlimited, j4 a full turn in degrees, j6 a slide) in a scene
    with a free-body prop, a slider prop and a table box on the world; no cameras, no floor."""
    folder = Path(folder)
    if not (folder / "meshes" / "l1.stl").is_file():
        write_meshes(folder / "meshes")
    p = folder / name
    p.write_text(ARM.format(world=world, extra=extra))
    return p


URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base_link">
    <visual><geometry><mesh filename="package://two_link/meshes/base.stl"/></geometry></visual>
    <collision><geometry><box size="0.2 0.2 0.05"/></geometry></collision>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base_link"/><child link="arm_link"/>
    <origin xyz="0 0 0.05"/><axis xyz="0 1 0"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>
  </joint>
  <link name="arm_link">
    <visual><geometry><mesh filename="package://two_link/meshes/l2.stl"/></geometry></visual>
    <collision><geometry><mesh filename="package://two_link/meshes/l2.stl"/></geometry></collision>
  </link>
  <joint name="spin" type="continuous">
    <parent link="arm_link"/><child link="hand_link"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
  </joint>
  <link name="hand_link">
    <visual><geometry><mesh filename="package://two_link/meshes/l4.stl"/></geometry></visual>
  </link>
  <joint name="tool" type="fixed">
    <parent link="hand_link"/><child link="tool_link"/><origin xyz="0 0 0.06"/>
  </joint>
  <link name="tool_link"/>
</robot>
"""


def write_urdf(folder: Path) -> Path:
    folder = Path(folder)
    write_meshes(folder / "meshes")
    p = folder / "two_link.urdf"
    p.write_text(URDF)
    return p


# A 3-joint arm none of the damage code knows: its last link is rotated against its parent and
# carries the end-effector site along its own x axis.
ARM3 = """
<mujoco model="arm3">
  <compiler angle="radian"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="base"><geom name="base" type="box" size=".05 .05 .02" pos="0 0 .02"/>
      <body name="l1" pos="0 0 .04"><joint name="j1" axis="0 0 1" range="-3 3"/>
        <geom name="g1" type="capsule" fromto="0 0 0 0 0 .2" size=".02"/>
        <body name="l2" pos="0 0 .2"><joint name="j2" axis="0 1 0" range="-1.5 1.5"/>
          <geom name="g2" type="box" size=".1 .015 .015" pos=".1 0 0"/>
          <body name="l3" pos=".2 0 0" quat="0.9238795 0 -0.3826834 0">
            <joint name="j3" axis="0 1 0" range="-1.5 1.5"/>
            <geom name="g3" type="box" size=".05 .01 .01" pos=".05 0 0"/>
            <site name="tip" pos=".1 0 0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def write_arm3(folder: Path, name: str = "arm3.xml") -> Path:
    """The 3-joint primitive arm (j1, j2, j3; end-effector site `tip`) as an MJCF file."""
    p = Path(folder) / name
    p.write_text(ARM3)
    return p
