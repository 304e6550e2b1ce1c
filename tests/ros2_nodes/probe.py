"""A plain rclpy node: subscribes /clock, /joint_states, /odom, /tf, /ground_truth, /markers,
/robot_description and /tf_static,
optionally drives (`--wheels L,R` for a while, or `--cmd-vel V,SECONDS` on sim time), and
writes what it received as JSON lines to the file given. No wheelmesh import."""

import argparse
import json
import time

import rclpy
from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

DEEP = 1000  # a reliable reader's history: this probe writes every message as it comes, and must not fall behind


def ns(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("output")
    parser.add_argument("--seconds", type=float, default=5.0, help="wall seconds to listen")
    parser.add_argument("--wheels", default=None)
    parser.add_argument("--cmd-vel", default=None, help="V,SECONDS: m/s for SECONDS of sim time, at 10 Hz")
    args = parser.parse_args()
    rclpy.init()
    node = Node("probe", parameter_overrides=[Parameter("use_sim_time", value=True)])
    out = open(args.output, "w")  # noqa: SIM115 (closed at the end; the callbacks write to it)

    def odometry(topic):
        def write(m):
            p, q = m.pose.pose.position, m.pose.pose.orientation
            out.write(json.dumps({"topic": topic, "stamp": ns(m.header.stamp), "frame": m.header.frame_id,
                                  "child": m.child_frame_id, "x": p.x, "y": p.y, "qz": q.z, "qw": q.w,
                                  "v": m.twist.twist.linear.x, "omega": m.twist.twist.angular.z,
                                  "covariance": list(m.pose.covariance)}) + "\n")
        return write

    node.create_subscription(Clock, "/clock", lambda m: out.write(json.dumps(
        {"topic": "/clock", "stamp": ns(m.clock)}) + "\n"), DEEP)
    node.create_subscription(JointState, "/joint_states", lambda m: out.write(json.dumps(
        {"topic": "/joint_states", "stamp": ns(m.header.stamp), "name": list(m.name),
         "position": list(m.position), "velocity": list(m.velocity)}) + "\n"), DEEP)
    node.create_subscription(Odometry, "/odom", odometry("/odom"), DEEP)

    def transforms(m):
        for t in m.transforms:
            out.write(json.dumps({"topic": "/tf", "stamp": ns(t.header.stamp), "parent": t.header.frame_id,
                                  "child": t.child_frame_id, "x": t.transform.translation.x,
                                  "y": t.transform.translation.y, "qz": t.transform.rotation.z,
                                  "qw": t.transform.rotation.w}) + "\n")

    node.create_subscription(TFMessage, "/tf", transforms, DEEP)
    node.create_subscription(Odometry, "/ground_truth", odometry("/ground_truth"), DEEP)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(MarkerArray, "/markers", lambda m: out.write(json.dumps(
        {"topic": "/markers", "count": len(m.markers)}) + "\n"), latched)
    node.create_subscription(String, "/robot_description", lambda m: out.write(json.dumps(
        {"topic": "/robot_description", "urdf": m.data}) + "\n"), latched)

    def static_transforms(m):
        for t in m.transforms:
            offset = t.transform.translation
            out.write(json.dumps({"topic": "/tf_static", "parent": t.header.frame_id, "child": t.child_frame_id,
                                  "xyz": [offset.x, offset.y, offset.z]}) + "\n")

    node.create_subscription(TFMessage, "/tf_static", static_transforms, latched)
    left = node.create_publisher(Float64, "left_wheel_cmd_vel", 10)
    right = node.create_publisher(Float64, "right_wheel_cmd_vel", 10)
    twist = node.create_publisher(Twist, "/cmd_vel", 10)
    deadline = time.monotonic() + 20
    while left.get_subscription_count() == 0 or twist.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.05)
        if time.monotonic() > deadline:
            raise SystemExit("no bridge subscribes")
    if args.wheels:
        rates = [float(value) for value in args.wheels.split(",")]
        left.publish(Float64(data=rates[0]))
        right.publish(Float64(data=rates[1]))
    if args.cmd_vel:
        speed, seconds = (float(value) for value in args.cmd_vel.split(","))
        state = {"first": None}

        def send():
            now = node.get_clock().now().nanoseconds
            state["first"] = state["first"] or now
            if now - state["first"] < seconds * 1e9:
                message = Twist()
                message.linear.x = speed
                twist.publish(message)

        node.create_timer(0.1, send)
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    out.close()
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
