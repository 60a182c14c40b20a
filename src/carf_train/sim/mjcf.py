"""MJCF for the carf tasks: a table, a Cartesian carriage with a parallel-jaw gripper, two cameras.

Everything is built as a string here (no external assets), so the scene runs unchanged on
mujoco 3.3 and on the newest release. Geometry, in metres, world frame z up, table top at z = 0:

- carriage: three slide joints (x, y, z) driven by position actuators; its origin *is* the end
  effector point (the centre between the finger pads), so ``ee_pos = (q_x, q_y, q_z)``;
- gripper: two fingers sliding along y, each by ``q`` in [0, FINGER_TRAVEL]; the raw opening is the
  gap between the pads, ``q_left + q_right`` in [0, 2 * FINGER_TRAVEL] (``OPEN`` .. ``CLOSED``);
- cameras (``CAMERAS``): ``front``, fixed above the table's front edge, and ``wrist``, on the carriage 8 cm to
  the fingers' -x side and 6 cm up, looking down across them (it moves with the end effector: an eye-in-hand
  camera that sees the block between the fingers);
- blocks: free bodies of half size ``BLOCK_HALF``, narrow enough that a grasped block leaves the
  gripper well past half closed (the labeler splits subtasks at normalised gripper 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass

FINGER_TRAVEL = 0.04  # per finger
OPEN = 2 * FINGER_TRAVEL  # raw opening (m) when fully open: what /gripper/joint_states reports
CLOSED = 0.0  # raw opening when fully closed
BLOCK_HALF = 0.012
FINGER_HALF = (0.008, 0.005, 0.010)  # x, y, z half sizes of a finger pad
WORKSPACE_LO = (-0.30, -0.30, 0.005)
WORKSPACE_HI = (0.30, 0.30, 0.35)
TIMESTEP = 0.002
CAMERAS = ("front", "wrist")  # the scene's cameras, by their MJCF names

COLORS = {
    "red": "0.85 0.15 0.15 1",
    "green": "0.2 0.7 0.25 1",
    "blue": "0.2 0.35 0.85 1",
    "yellow": "0.9 0.8 0.2 1",
    "purple": "0.6 0.3 0.75 1",
}


@dataclass(frozen=True)
class Bin:
    """An open tray on the table: a floor and four low walls."""

    name: str
    half: float = 0.05  # inner half width
    wall: float = 0.03  # wall height
    rgba: str = "0.55 0.45 0.35 1"


def _block(name: str, color: str) -> str:
    return f"""
    <body name="{name}" pos="0 0 {BLOCK_HALF}">
      <freejoint name="{name}"/>
      <geom name="{name}" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {BLOCK_HALF}" mass="0.05"
            rgba="{COLORS[color]}" friction="1.2 0.01 0.001" condim="4"/>
    </body>"""


def _bin(b: Bin) -> str:
    h, w, t = b.half, b.wall, 0.004
    walls = []
    for i, (px, py, sx, sy) in enumerate(
        [(h + t, 0, t, h + 2 * t), (-h - t, 0, t, h + 2 * t), (0, h + t, h, t), (0, -h - t, h, t)]
    ):
        walls.append(f'<geom name="{b.name}_wall{i}" type="box" pos="{px} {py} {w / 2}" size="{sx} {sy} {w / 2}" rgba="{b.rgba}"/>')
    return f"""
    <body name="{b.name}" mocap="true" pos="0 0 0">
      <geom name="{b.name}_floor" type="box" pos="0 0 0.001" size="{h} {h} 0.001" rgba="{b.rgba}" contype="0" conaffinity="0"/>
      {"".join(walls)}
    </body>"""


def scene_xml(blocks: list[tuple[str, str]], bins: tuple[Bin, ...] = (), markers: tuple[str, ...] = ()) -> str:
    """The whole scene. ``blocks``: (body name, colour); ``markers``: names of visual-only target
    spheres (mocap bodies the task moves at reset); ``bins``: trays (mocap bodies, placed at reset)."""
    fx, fy, fz = FINGER_HALF
    lo, hi = WORKSPACE_LO, WORKSPACE_HI
    marker_xml = "".join(
        f'<body name="{m}" mocap="true" pos="0 0 0.2"><geom name="{m}" type="{"cylinder" if m == "pad" else "sphere"}" '
        f'size="{"0.02 0.001" if m == "pad" else "0.012"}" rgba="1 0.6 0 0.45" contype="0" conaffinity="0"/></body>'
        for m in markers
    )
    return f"""
<mujoco model="carf_carriage">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.004 1"/>
  </default>
  <worldbody>
    <light pos="0 -0.4 1.2" dir="0 0.3 -1" diffuse="0.45 0.45 0.45" castshadow="false"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.45 0.45 0.02" rgba="0.55 0.5 0.45 1"/>
    <camera name="front" pos="0 -0.36 0.34" xyaxes="1 0 0 0 0.577 0.816" fovy="55"/>
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" damping="60"/>
      <joint name="y" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" damping="60"/>
      <joint name="z" type="slide" axis="0 0 1" range="{lo[2]} {hi[2]}" damping="60"/>
      <geom name="palm" type="box" pos="0 0 {fz + 0.012}" size="0.012 {FINGER_TRAVEL + 2 * fy + 0.004} 0.008"
            mass="0.25" rgba="0.3 0.3 0.32 1"/>
      <geom name="mast" type="cylinder" pos="0 0 {fz + 0.12}" size="0.008 0.1" mass="0.01" rgba="0.3 0.3 0.32 1"
            contype="0" conaffinity="0"/>
      <site name="ee" pos="0 0 0" size="0.004" rgba="1 1 1 0.4"/>
      <camera name="wrist" pos="-0.08 0 0.06" xyaxes="0 -1 0 0.6 0 0.8" fovy="80"/>
      <body name="finger_left" pos="0 {fy} 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" damping="4"/>
        <geom name="finger_left" type="box" size="{fx} {fy} {fz}" mass="0.02" rgba="0.15 0.15 0.15 1"
              friction="1.5 0.02 0.001" condim="4"/>
      </body>
      <body name="finger_right" pos="0 {-fy} 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" damping="4"/>
        <geom name="finger_right" type="box" size="{fx} {fy} {fz}" mass="0.02" rgba="0.15 0.15 0.15 1"
              friction="1.5 0.02 0.001" condim="4"/>
      </body>
    </body>
    {"".join(_bin(b) for b in bins)}
    {"".join(_block(n, c) for n, c in blocks)}
    {marker_xml}
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="x" joint="x" kp="2000" ctrlrange="{lo[0]} {hi[0]}"/>
    <position name="y" joint="y" kp="2000" ctrlrange="{lo[1]} {hi[1]}"/>
    <position name="z" joint="z" kp="2000" ctrlrange="{lo[2]} {hi[2]}"/>
    <position name="finger_left" joint="finger_left" kp="200" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-4 4"/>
    <position name="finger_right" joint="finger_right" kp="200" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-4 4"/>
  </actuator>
</mujoco>
"""
