"""The robot's shape as a URDF: the simulator builds its body from it (with the true
geometry) and the recorder draws it (with the nominal one). base_link is on the wheel axle,
mid-way between the wheels; the wheel joints turn about y. A light spoke on each wheel
shows it turn in a viewer (a visual only: PyBullet's dynamics use the collision shapes)."""

from __future__ import annotations

import math

CHASSIS_SIZE = (0.30, 0.26, 0.08)  # m, x y z
CHASSIS_OFFSET_X = -0.06  # chassis centre behind the axle: the caster carries some load
CASTER_RADIUS = 0.025
CASTER_X = -0.18
TYRE_WIDTH = 0.025


def link_origins(radius_left: float, radius_right: float, separation: float) -> dict[str, tuple[float, float, float]]:
    """Where each link hangs from base_link (its joint's origin, m): the URDF's and the ROS
    bridge's /tf_static, from one place."""
    mean_radius = (radius_left + radius_right) / 2.0
    return {"left_wheel": (0.0, separation / 2.0, radius_left - mean_radius),  # each wheel's lowest point on the ground
            "right_wheel": (0.0, -separation / 2.0, radius_right - mean_radius),
            "caster": (CASTER_X, 0.0, -mean_radius + CASTER_RADIUS)}


def robot_urdf(radius_left: float, radius_right: float, separation: float, *, chassis_mass: float = 2.0,
               wheel_mass: float = 0.2, name: str = "diffbot",
               body_rgba: str = "0.2 0.45 0.8 1") -> str:
    """URDF of the robot; base_link sits on the wheel axle, mid-way between the wheels."""
    cx, cy, cz = CHASSIS_SIZE
    origins = link_origins(radius_left, radius_right, separation)

    def wheel(side: str, radius: float) -> str:
        x, y, z = origins[f"{side}_wheel"]
        return f"""
  <link name="{side}_wheel">
    <inertial><mass value="{wheel_mass}"/>
      <inertia ixx="{wheel_mass * radius**2 / 4}" iyy="{wheel_mass * radius**2 / 2}"
               izz="{wheel_mass * radius**2 / 4}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin rpy="{math.pi / 2} 0 0"/><geometry><cylinder radius="{radius}" length="{TYRE_WIDTH}"/></geometry>
      <material name="tyre"><color rgba="0.1 0.1 0.1 1"/></material></visual>
    <visual><geometry><box size="{1.8 * radius} {TYRE_WIDTH + 0.004} 0.012"/></geometry>
      <material name="spoke"><color rgba="0.95 0.95 0.95 1"/></material></visual>
    <collision><geometry><sphere radius="{radius}"/></geometry></collision>
  </link>
  <joint name="{side}_wheel_joint" type="continuous">
    <parent link="base_link"/><child link="{side}_wheel"/>
    <origin xyz="{x} {y} {z}"/><axis xyz="0 1 0"/>
  </joint>"""

    left = wheel("left", radius_left)
    right = wheel("right", radius_right)
    caster_x, caster_y, caster_z = origins["caster"]
    return f"""<?xml version="1.0"?>
<robot name="{name}">
  <link name="base_link">
    <inertial><origin xyz="{CHASSIS_OFFSET_X} 0 {cz / 2}"/><mass value="{chassis_mass}"/>
      <inertia ixx="{chassis_mass * (cy**2 + cz**2) / 12}" iyy="{chassis_mass * (cx**2 + cz**2) / 12}"
               izz="{chassis_mass * (cx**2 + cy**2) / 12}" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="{CHASSIS_OFFSET_X} 0 {cz / 2}"/><geometry><box size="{cx} {cy} {cz}"/></geometry>
      <material name="body"><color rgba="{body_rgba}"/></material></visual>
    <collision><origin xyz="{CHASSIS_OFFSET_X} 0 {cz / 2}"/>
      <geometry><box size="{cx} {cy} {cz}"/></geometry></collision>
  </link>
  <link name="caster">
    <inertial><mass value="0.05"/><inertia ixx="1e-5" iyy="1e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><sphere radius="{CASTER_RADIUS}"/></geometry></visual>
    <collision><geometry><sphere radius="{CASTER_RADIUS}"/></geometry></collision>
  </link>
  <joint name="caster_joint" type="fixed">
    <parent link="base_link"/><child link="caster"/><origin xyz="{caster_x} {caster_y} {caster_z}"/>
  </joint>{left}{right}
</robot>
"""
