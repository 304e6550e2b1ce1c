"""The ROS half of `wheelmesh ros2`: one rclpy node, its publishers, subscriptions and the
`/mark_position` service (topics and QoS: shared/contract/ros2_topics.py).

rclpy spins on threads of its own (two: a mark waits for the marker recorder, the wheel
commands must not wait behind it); its callbacks only put events into the mesh node's
inbox. rclpy's own signal handlers are off: the service's stop event ends everything.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable

import rclpy
from geometry_msgs.msg import TransformStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from std_srvs.srv import Empty
from visualization_msgs.msg import Marker, MarkerArray

from services.nodes.ros2_bridge.service import BodyTwist, WheelRate
from shared.contract import ros2_topics as ros
from shared.mesh.bus import RequestError

try:  # no wheel of tf2_msgs exists (docs/ros2.md): /tf only where it is installed
    from tf2_msgs.msg import TFMessage
except ImportError:
    TFMessage = None

NODE_NAME = "wheelmesh_bridge"
# The element type of the sequences of messages the bridge fills.
ELEMENTS = {("MarkerArray", "markers"): Marker, ("TFMessage", "transforms"): TransformStamped}


def fill(message, fields: dict):
    """Set `message`'s fields from nested dicts (shared/contract/ros2_topics.py); `message`."""
    for name, value in fields.items():
        if isinstance(value, dict):
            fill(getattr(message, name), value)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            element = ELEMENTS[(type(message).__name__, name)]
            setattr(message, name, [fill(element(), item) for item in value])
        else:
            setattr(message, name, value)
    return message

PER_TICK_DEPTH = 1000  # samples a per-tick topic's writer keeps (see RosSide)


class RosSide:
    def __init__(self, inbox: queue.SimpleQueue, mark_now: Callable[[], None], *, namespace: str = "",
                 log: logging.Logger):
        self.log = log
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(NODE_NAME, namespace=namespace, context=self.context)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # Every tick's topics keep 1000 samples (3.3 s at x5) for a subscriber that falls
        # behind: a reliable writer drops what its history no longer holds. With 10, a
        # subscriber process descheduled for 33 ms lost ticks; with 100 (1/3 s), one two
        # tests at a time on 2 cores lost a /clock.
        per_tick = QoSProfile(depth=PER_TICK_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        types = {ros.CLOCK: (Clock, per_tick), ros.JOINT_STATES: (JointState, per_tick), ros.ODOM: (Odometry, per_tick),
                 ros.GROUND_TRUTH: (Odometry, per_tick), ros.MARKERS: (MarkerArray, latched),
                 ros.ROBOT_DESCRIPTION: (String, latched)}
        if TFMessage is not None:
            types[ros.TF] = (TFMessage, per_tick)
            types[ros.TF_STATIC] = (TFMessage, latched)
        else:
            log.warning("tf2_msgs is not installed (it has no wheel): no /tf; odom -> base_link is in /odom")
        self.types = {topic.name: message_type for topic, (message_type, _qos) in types.items()}
        self.publishers = {topic.name: self.node.create_publisher(message_type, topic.name, qos)
                           for topic, (message_type, qos) in types.items()}
        # The commands in a reentrant group: their callbacks only queue, and in one mutually
        # exclusive group the executor left the right wheel's message waiting behind the
        # left's (up to 31 ms, measured: a lockstep tick's answer came late).
        commands = ReentrantCallbackGroup()
        for side, topic in enumerate((ros.LEFT_WHEEL, ros.RIGHT_WHEEL)):
            self.node.create_subscription(Float64, topic.name, lambda msg, side=side: inbox.put(
                WheelRate(side, msg.data, time.monotonic())), reliable, callback_group=commands)
        self.node.create_subscription(Twist, ros.CMD_VEL.name, lambda msg: inbox.put(
            BodyTwist(msg.linear.x, msg.angular.z, time.monotonic())), reliable, callback_group=commands)

        def mark(_request, response):
            try:
                mark_now()
            except RequestError as exc:
                log.warning("/mark_position: no marker: %s", exc)
            return response

        self.node.create_service(Empty, ros.MARK_POSITION.name, mark,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.executor = MultiThreadedExecutor(num_threads=2, context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, name="rclpy", daemon=True)
        self.thread.start()
        log.info("ROS 2 node /%s%s up (rmw %s): publishing %s", NODE_NAME, f" in {namespace}" if namespace else "",
                 rclpy.get_rmw_implementation_identifier(), ", ".join(self.publishers))

    def driver_present(self) -> bool:
        """A ROS node drives: it publishes on a command topic and its /clock subscription
        is matched to ours (its first /clock will reach it)."""
        commands = sum(self.node.count_publishers(topic.name) for topic in (ros.LEFT_WHEEL, ros.RIGHT_WHEEL,
                                                                           ros.CMD_VEL))
        return commands > 0 and self.publishers[ros.CLOCK.name].get_subscription_count() > 0

    def _spin(self) -> None:
        with contextlib.suppress(ExternalShutdownException):  # the context shut down under it: done
            self.executor.spin()

    def publish(self, topic: ros.Topic, fields: dict) -> None:
        publisher = self.publishers.get(topic.name)
        if publisher is not None:
            publisher.publish(fill(self.types[topic.name](), fields))

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self.thread.join(timeout=5.0)
