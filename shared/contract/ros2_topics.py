"""The mesh's face in ROS 2: topic names, types and QoS, and every message's fields from
the mesh's own values (no second computation: a pose on `/odom` is the odometry's row to
the bit). Plain nested dicts, no ROS import: the live bridge (`wheelmesh ros2`) fills
rclpy messages with them, the rosbag2 writer (`wheelmesh record --format rosbag2`)
rosbags' classes, so both say the same.

Frames (REP 105): `odom` -> `base_link` is the odometry's; the truth is in `world`, as
Gazebo's ground-truth plugins publish it (`world` and `odom` coincide at the start of a
run: the mission resets both to the robot's start).
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.contract.messages import (
    BASE_FRAME,
    ODOM_FRAME,
    Marker,
    Odometry,
    SimInfo,
    Transform,
    yaw_to_quaternion,
)
from shared.contract.robot_model import link_origins, robot_urdf

WORLD_FRAME = "world"
JOINTS = ("left_wheel_joint", "right_wheel_joint")


@dataclass(frozen=True)
class Topic:
    name: str
    type: str  # ROS 2's name of the type, e.g. "nav_msgs/msg/Odometry"
    qos: str  # what a subscriber must ask for, in words (the README's table)


CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", "reliable, volatile, depth 1000 (a best-effort subscriber matches)")
JOINT_STATES = Topic("/joint_states", "sensor_msgs/msg/JointState", "reliable, volatile, depth 1000")
ODOM = Topic("/odom", "nav_msgs/msg/Odometry", "reliable, volatile, depth 1000")
TF = Topic("/tf", "tf2_msgs/msg/TFMessage", "reliable, volatile, depth 1000")
GROUND_TRUTH = Topic("/ground_truth", "nav_msgs/msg/Odometry", "reliable, volatile, depth 1000")
MARKERS = Topic("/markers", "visualization_msgs/msg/MarkerArray",
                "reliable, transient local, depth 1 (every marker so far, again at each new one)")
LEFT_WHEEL = Topic("left_wheel_cmd_vel", "std_msgs/msg/Float64", "reliable, depth 10; rad/s, held until the next")
RIGHT_WHEEL = Topic("right_wheel_cmd_vel", "std_msgs/msg/Float64", "reliable, depth 10; rad/s, held until the next")
CMD_VEL = Topic("/cmd_vel", "geometry_msgs/msg/Twist", "reliable, depth 10; stops after 0.5 s of sim time without one")
ROBOT_DESCRIPTION = Topic("/robot_description", "std_msgs/msg/String",
                          "reliable, transient local, depth 1: the URDF, nominal geometry, again at a new sim run")
TF_STATIC = Topic("/tf_static", "tf2_msgs/msg/TFMessage",
                  "reliable, transient local, depth 1: base_link to each wheel and the caster, as the URDF places them")
MARK_POSITION = Topic("/mark_position", "std_srvs/srv/Empty", "a service: a marker at that moment")
PUBLISHED = (CLOCK, JOINT_STATES, ODOM, TF, GROUND_TRUTH, MARKERS)  # the streams (and a bag's topics)
DESCRIBED = (ROBOT_DESCRIPTION, TF_STATIC)  # the robot itself, once per sim run: RViz and Foxglove draw it
CMD_VEL_TIMEOUT_NS = 500_000_000  # as diff_drive_controller's cmd_vel_timeout, in sim time


def stamp(stamp_ns: int) -> dict:
    return {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}


def header(stamp_ns: int, frame_id: str) -> dict:
    return {"stamp": stamp(stamp_ns), "frame_id": frame_id}


def clock(stamp_ns: int) -> dict:
    return {"clock": stamp(stamp_ns)}


def joint_state(stamp_ns: int, positions: tuple[float, float], velocities: tuple[float, float]) -> dict:
    return {"header": header(stamp_ns, ""), "name": list(JOINTS), "position": list(positions),
            "velocity": list(velocities), "effort": []}


def _pose(x: float, y: float, quaternion: tuple[float, float, float, float]) -> dict:
    qx, qy, qz, qw = quaternion
    return {"position": {"x": x, "y": y, "z": 0.0}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}


def _twist(v: float, omega: float) -> dict:
    return {"linear": {"x": v, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": omega}}


def odometry(row: Odometry) -> dict:
    """`/odom` from one odometry row (shared/contract/messages.py `odometry_rows`): its pose
    covariance as the mesh publishes it (36 entries, or zeros where none is modelled); the
    twist covariance the batches do not carry (zeros)."""
    return {"header": header(row.stamp_ns, ODOM_FRAME), "child_frame_id": BASE_FRAME,
            "pose": {"pose": _pose(row.x, row.y, row.quaternion), "covariance": row.pose_covariance or [0.0] * 36},
            "twist": {"twist": _twist(row.v, row.omega), "covariance": row.twist_covariance or [0.0] * 36}}


def ground_truth(stamp_ns: int, x: float, y: float, theta: float, v: float, omega: float) -> dict:
    """`/ground_truth`: the sim's true pose of base_link in the world, exact (no covariance)."""
    return {"header": header(stamp_ns, WORLD_FRAME), "child_frame_id": BASE_FRAME,
            "pose": {"pose": _pose(x, y, yaw_to_quaternion(theta)), "covariance": [0.0] * 36},
            "twist": {"twist": _twist(v, omega), "covariance": [0.0] * 36}}


def odom_transform(row: Odometry) -> dict:
    """`/tf`'s odom -> base_link of one odometry row (geometry_msgs/TransformStamped)."""
    qx, qy, qz, qw = row.quaternion
    return {"header": header(row.stamp_ns, ODOM_FRAME), "child_frame_id": BASE_FRAME,
            "transform": {"translation": {"x": row.x, "y": row.y, "z": 0.0},
                          "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


def robot_description(info: SimInfo) -> dict:
    """The sim's URDF with the nominal geometry (the true one is the sim's secret), as the
    Rerun recorder draws it."""
    nominal = info.nominal
    return {"data": robot_urdf(nominal.radius, nominal.radius, nominal.separation)}


def static_transforms(info: SimInfo, stamp_ns: int) -> dict:
    """base_link to each of the URDF's other links at its joint's origin (the wheels turn
    about y; /joint_states gives their angles, robot_state_publisher-style tools turn them)."""
    nominal = info.nominal
    origins = link_origins(nominal.radius, nominal.radius, nominal.separation)
    return tf_message([{"header": header(stamp_ns, BASE_FRAME), "child_frame_id": link,
                        "transform": {"translation": {"x": x, "y": y, "z": z},
                                      "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}
                       for link, (x, y, z) in origins.items()])


def tf_message(transforms: list[dict]) -> dict:
    return {"transforms": transforms}


def transform(message: Transform) -> dict:
    """A mesh `Transform` (the odometry's `tf/odom/base_link`) as a TransformStamped."""
    (tx, ty, tz), (qx, qy, qz, qw) = message.translation, message.rotation
    return {"header": header(message.stamp_ns, message.parent_frame), "child_frame_id": message.child_frame,
            "transform": {"translation": {"x": tx, "y": ty, "z": tz}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


MARKER_SPHERE, MARKER_ADD = 2, 0  # visualization_msgs/Marker's type and action
TRUE_COLOUR = {"r": 0.2, "g": 0.8, "b": 0.2, "a": 1.0}
ODOM_COLOUR = {"r": 1.0, "g": 0.55, "b": 0.0, "a": 1.0}


def marker_array(markers: list[Marker]) -> dict:
    """Every marker so far: a sphere at its true pose (namespace `truth`, frame `world`) and
    one at its odometry pose (`odometry`, frame `odom`), id the marker's index, the label as text."""
    entries = []
    for marker in markers:
        for namespace, frame, pose, colour in (("truth", WORLD_FRAME, marker.truth, TRUE_COLOUR),
                                               ("odometry", ODOM_FRAME, marker.odom, ODOM_COLOUR)):
            if pose is None:
                continue
            entries.append({"header": header(marker.stamp_ns, frame), "ns": namespace, "id": marker.index,
                            "type": MARKER_SPHERE, "action": MARKER_ADD,
                            "pose": _pose(pose.x, pose.y, yaw_to_quaternion(pose.theta)),
                            "scale": {"x": 0.1, "y": 0.1, "z": 0.1}, "color": colour, "text": marker.label})
    return {"markers": entries}
