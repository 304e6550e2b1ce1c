"""A ROS 2 node written the way the seed's controller is (seed/000_...txt, "Controlador"):
a Float64 per wheel and action, a 0.1 s timer that drains a queue of timed actions, a
timer per action that ends it with 0.0, `/mark_position` after each drive, sim time.
It drives one lap of the boxes course (turn left, then 3.75 m, 2.9 m, 3.75 m, 2.9 m) by
the seed's inverse kinematics with the nominal geometry, then exits (`seed_controller.py N`:
the lap's first N legs). Plain rclpy: no
wheelmesh import."""

import math
import sys
import time
from collections import deque

import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64
from std_srvs.srv import Empty

RADIUS, SEPARATION = 0.05, 0.32  # m, the robot's nominal geometry
DRIVE, ROTATE = 3.0, 0.5  # rad/s, the seed's wheel speeds


class SeedController(Node):
    def __init__(self, legs=4):
        super().__init__("seed_controller", parameter_overrides=[Parameter("use_sim_time", value=True)])
        self.left_pub = self.create_publisher(Float64, "left_wheel_cmd_vel", 10)
        self.right_pub = self.create_publisher(Float64, "right_wheel_cmd_vel", 10)
        self.mark_position_client = self.create_client(Empty, "/mark_position")
        self.action_queue = deque()
        self.current_action = None
        self.action_timer = None
        self.pending_marks = []
        for leg in (3.75, 2.9, 3.75, 2.9)[:legs]:
            self.rotate(math.pi / 2 * (SEPARATION / 2) / (RADIUS * ROTATE), clockwise=False)
            self.move_forward(leg / (RADIUS * DRIVE), DRIVE)
        self.process_timer = self.create_timer(0.1, self.process_queue)

    def move_forward(self, duration, speed):
        self.action_queue.append(("FORWARD", duration, speed))

    def rotate(self, duration, clockwise=True):
        self.action_queue.append(("ROTATE", duration, clockwise))

    def process_queue(self):
        if self.current_action is None and self.action_queue:
            self.current_action = self.action_queue.popleft()
            kind, duration, detail = self.current_action
            if kind == "FORWARD":
                left = right = detail
            else:
                left, right = (ROTATE, -ROTATE) if detail else (-ROTATE, ROTATE)
            self.left_pub.publish(Float64(data=float(left)))
            self.right_pub.publish(Float64(data=float(right)))
            self.action_timer = self.create_timer(duration, self.complete_current_action)

    def complete_current_action(self):
        self.action_timer.cancel()
        self.destroy_timer(self.action_timer)
        self.left_pub.publish(Float64(data=0.0))
        self.right_pub.publish(Float64(data=0.0))
        if self.current_action[0] == "FORWARD":
            self.pending_marks.append(self.mark_position_client.call_async(Empty.Request()))
        self.current_action = None

    @property
    def done(self):
        return self.current_action is None and not self.action_queue and all(f.done() for f in self.pending_marks)


def main():
    rclpy.init()
    node = SeedController(legs=int(sys.argv[1]) if len(sys.argv) > 1 else 4)  # the lap's first legs only
    while not node.mark_position_client.wait_for_service(timeout_sec=1.0) or \
            node.left_pub.get_subscription_count() == 0:
        node.get_logger().info("waiting for the bridge")
    reported = time.monotonic()
    while rclpy.ok() and not node.done:
        rclpy.spin_once(node, timeout_sec=0.1)
        if time.monotonic() - reported > 10.0:  # where it is, for a test that times out
            reported = time.monotonic()
            node.get_logger().info(
                f"sim time {node.get_clock().now().nanoseconds * 1e-9:.1f} s; action {node.current_action}, "
                f"{len(node.action_queue)} queued; marks answered "
                f"{sum(f.done() for f in node.pending_marks)}/{len(node.pending_marks)}")
    print(f"marks {len(node.pending_marks)}", flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
