"""MJCF for the tabletop: table, a mocap-driven parallel gripper with a wrist camera, objects, fixtures.

The gripper is a free body welded (softly) to a mocap target, which is how an operational-space
controller behaves from the policy's point of view: the action moves a Cartesian pose target and
contacts push back. Objects and fixtures come from the task family, so every suite shares one scene
builder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

CUBE_HALF = 0.02
PLATE_RADIUS = 0.07
PLATE_HALF_HEIGHT = 0.005
FINGER_TRAVEL = 0.045  # per finger, metres from the centre line
TABLE_HALF = (0.4, 0.5)


@dataclass(frozen=True)
class ObjectSpec:
    """A movable object (free joint) or a static fixture, by name, shape and colour."""

    name: str
    shape: Literal["cube", "cylinder", "plate"]
    rgba: tuple[float, float, float, float]
    movable: bool = True


CYLINDER_HALF_HEIGHT = CUBE_HALF * 1.25


def half_height(shape: str) -> float:
    """Height of an object's centre above the surface it rests on."""
    return {"cube": CUBE_HALF, "cylinder": CYLINDER_HALF_HEIGHT, "plate": PLATE_HALF_HEIGHT}[shape]


def _geom(spec: ObjectSpec) -> str:
    rgba = " ".join(f"{c:g}" for c in spec.rgba)
    if spec.shape == "cube":
        return (
            f'<geom name="{spec.name}" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" '
            f'rgba="{rgba}" mass="0.05" friction="1.5 0.01 0.001" condim="4"/>'
        )
    if spec.shape == "cylinder":
        return (
            f'<geom name="{spec.name}" type="cylinder" size="{CUBE_HALF} {CYLINDER_HALF_HEIGHT}" '
            f'rgba="{rgba}" mass="0.05" friction="1.5 0.01 0.001" condim="4"/>'
        )
    return (
        f'<geom name="{spec.name}" type="cylinder" size="{PLATE_RADIUS} {PLATE_HALF_HEIGHT}" '
        f'rgba="{rgba}" friction="1 0.01 0.001"/>'
    )


def build_mjcf(objects: list[ObjectSpec], image_size: int = 128) -> str:
    """The whole scene as an MJCF string; objects start at the origin and are placed at reset."""
    bodies = []
    for spec in objects:
        z = half_height(spec.shape)
        joint = f'<freejoint name="{spec.name}_joint"/>' if spec.movable else ""
        bodies.append(f'<body name="{spec.name}" pos="0 0 {z}">{joint}{_geom(spec)}</body>')
    tx, ty = TABLE_HALF
    return f"""
<mujoco model="svvla_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="wood" type="2d" builtin="checker" rgb1="0.62 0.48 0.34" rgb2="0.58 0.44 0.31"
             width="64" height="64"/>
    <material name="table" texture="wood" texrepeat="6 6"/>
    <texture name="sky" type="skybox" builtin="flat" rgb1="0.55 0.6 0.66" width="8" height="8"/>
    <texture name="floor" type="2d" builtin="flat" rgb1="0.3 0.32 0.35" width="8" height="8"/>
    <material name="floor" texture="floor"/>
  </asset>
  <worldbody>
    <light pos="0.3 0 1.2" dir="-0.2 0 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" material="floor"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="{tx} {ty} 0.025" material="table"
          friction="1 0.01 0.001"/>
    <camera name="agentview" pos="0.5 0 0.62" xyaxes="0 1 0 -0.763 0 0.646" fovy="55"/>
    <body name="gripper_target" mocap="true" pos="0 0 0.25"/>
    <body name="gripper" pos="0 0 0.25" gravcomp="1">
      <freejoint name="gripper_joint"/>
      <site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      <geom name="palm" type="box" pos="0 0 0.045" size="0.02 0.06 0.012" rgba="0.25 0.25 0.28 1" mass="0.3"/>
      <geom name="wrist_link" type="cylinder" pos="0 0 0.09" size="0.025 0.035" rgba="0.85 0.85 0.88 1"
            mass="0.2" contype="0" conaffinity="0"/>
      <camera name="wrist" pos="0.05 0 0.06" xyaxes="0 1 0 -0.97 0 0.26" fovy="75"/>
      <body name="finger_left" pos="0 0.006 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" damping="5" armature="0.01"/>
        <geom name="finger_left" type="box" pos="0 0.005 0.005" size="0.012 0.005 0.028" rgba="0.2 0.2 0.22 1"
              mass="0.05" friction="2 0.02 0.001" condim="4"/>
      </body>
      <body name="finger_right" pos="0 -0.006 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" damping="5" armature="0.01"/>
        <geom name="finger_right" type="box" pos="0 -0.005 0.005" size="0.012 0.005 0.028" rgba="0.2 0.2 0.22 1"
              mass="0.05" friction="2 0.02 0.001" condim="4"/>
      </body>
    </body>
    {"".join(bodies)}
  </worldbody>
  <equality>
    <weld body1="gripper_target" body2="gripper" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <position name="fingers" joint="finger_left" kp="300" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-20 20"/>
  </actuator>
  <contact>
    <exclude body1="gripper" body2="finger_left"/>
    <exclude body1="gripper" body2="finger_right"/>
  </contact>
</mujoco>
"""
