"""`wheelmesh ros2`: a mesh service that is also a ROS 2 node (rclpy on Fast DDS), so ROS 2
code and tools drive and read the robot. Installed with `uv sync --extra ros2`.

ROS -> mesh: `left_wheel_cmd_vel` and `right_wheel_cmd_vel` (std_msgs/Float64, rad/s; a
value holds until the next, as the seed's Gazebo velocity controllers did) and `/cmd_vel`
(geometry_msgs/Twist, through the nominal inverse kinematics, within the wheel limit; it
stops after 0.5 s of sim time without one, as diff_drive_controller's cmd_vel_timeout)
become `cmd/wheels`, sent again at every state batch while a rate is held (the sim stops
wheels after `--command-timeout` without a command); `/mark_position` (std_srvs/Empty)
asks `markers/mark` for the newest tick.
Mesh -> ROS: every row of `state` as `/clock`, `/joint_states` and `/ground_truth`; every
row of `odom/batch` as `/odom` and `/tf` (tf2_msgs has no wheel: `--build-tf2-msgs` builds
its type support into this environment, tf2_msgs_build.py); the markers as
`/markers` (the names, types and fields: shared/contract/ros2_topics.py).

Time: the sim paced (`--realtime-factor F`, no lockstep), a ROS node with use_sim_time
follows `/clock` F times faster than real time, as under Gazebo. In lockstep the bridge
is no participant: it never holds the sim; ROS nodes see `/clock` at the pace the
participants allow, and a ROS command applies from the tick it reaches the sim at (not
deterministic: a lockstep run is bit-identical without ROS commands). A wheelmesh
controller's promised rates win over `cmd/wheels`: to drive from ROS, run the mesh
without it (`wheelmesh up --ros2 --without controller`).

Threads: rclpy spins on a thread of its own; its callbacks only put events into this
node's inbox (and the service waits for its marker), and the node's thread publishes.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass

from shared.contract import ros2_topics as ros
from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_REPLY_TIMEOUT_S,
    Marker,
    MarkerList,
    MarkRequest,
    OdometryBatch,
    SimInfo,
    StateBatch,
    WheelCommand,
    odometry_rows,
)
from shared.core.kinematics import WheelGeometry, limited_wheel_rates
from shared.core.limits import WheelLimits
from shared.mesh.bus import Answer, Bus, RequestError
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments

DESCRIBE_RETRY_S = 1.0
DESCRIBE_TIMEOUT_S = 2.0
DESCRIBE_TAG = "describe"
INSTALL_HINT = "the ROS 2 bridge needs the ros2 extra: uv sync --extra ros2"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--ros-namespace", default="", help="the ROS node's namespace (default: none)")
    parser.add_argument("--max-wheel-rate", type=float, default=WheelLimits.max_rate,
                        help="rad/s: /cmd_vel is scaled down to it, its curvature kept (the sim's own limit)")
    parser.add_argument("--build-tf2-msgs", action="store_true",
                        help="build tf2_msgs' type support into this environment and exit (no wheel exists; needs "
                             "the ros2-build extra, cmake, ninja and a compiler): then the bridge publishes /tf")


def run(args: argparse.Namespace) -> int:
    if args.build_tf2_msgs:
        from services.nodes.ros2_bridge.tf2_msgs_build import BuildFailed, build_tf2_msgs
        try:
            print(f"wheelmesh ros2: {build_tf2_msgs()}", flush=True)
        except BuildFailed as exc:
            raise ConfigError(str(exc)) from exc
        return 0
    if not args.max_wheel_rate > 0:
        raise ConfigError("--max-wheel-rate must be positive")
    try:
        from services.nodes.ros2_bridge.ros_side import RosSide
    except ImportError as exc:
        raise ConfigError(f"{INSTALL_HINT} ({exc})") from exc
    with ServiceContext(args, "ros2") as ctx:
        bridge = Ros2Bridge(ctx.bus, ctx.keys, ctx.stop, max_wheel_rate=args.max_wheel_rate)
        side = RosSide(bridge.inbox, bridge.mark_now, namespace=args.ros_namespace, log=bridge.log)
        bridge.attach(side)
        try:
            bridge.run()
        finally:
            side.close()
    return 0


@dataclass(frozen=True)
class WheelRate:
    """A `left_wheel_cmd_vel` or `right_wheel_cmd_vel` from ROS."""

    side: int  # 0 left, 1 right
    rate: float  # rad/s


@dataclass(frozen=True)
class BodyTwist:
    """A `/cmd_vel` from ROS: forward speed (m/s) and yaw rate (rad/s)."""

    v: float
    omega: float


class Ros2Bridge(Node):
    """The mesh half: what ROS sends becomes `cmd/wheels` and marks, what the mesh streams
    goes to `side` (RosSide, or a test's recorder of calls)."""

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, *, max_wheel_rate: float = WheelLimits.max_rate):
        super().__init__("ros2", bus, keys, stop)
        self.side = None
        self.max_wheel_rate = max_wheel_rate
        self.geometry: SimInfo | None = None  # the nominal geometry for /cmd_vel, from sim/info
        self.newest_ns = -1  # the newest tick the sim has published (read by the ROS thread's marks)
        self.epoch: int | None = None
        self.newest_odom_ns = -1
        self.described: int | None = None  # the sim run whose robot /robot_description and /tf_static show
        self.describe_after = 0.0  # monotonic s: sim/info is asked again after this, not at every batch
        self.describing = False  # a sim/info for the description is under way
        self.held = [0.0, 0.0]  # the wheel rates ROS asked for last
        self.driving = False  # a rate is held (sent again each batch)
        self.twist_until_ns: int | None = None  # /cmd_vel: the rates stop at this sim time
        self.markers: list[Marker] = []
        self.command_pub = bus.publisher(keys.cmd_wheels)
        self.on(WheelRate, self._on_wheel_rate)
        self.on(BodyTwist, self._on_twist)
        self.on(Answer, self._on_description)
        self.subscribe(keys.state, StateBatch, self._on_state)
        self.subscribe(keys.odom_batch, OdometryBatch, self._on_odometry)
        self.subscribe(keys.marker_added, Marker, self._on_marker)
        self.serve_stats()

    def attach(self, side) -> None:
        self.side = side
        try:
            self.markers = list(self.bus.request(self.keys.markers, None, MarkerList, timeout=2.0).markers)
        except RequestError:
            self.markers = []
        if self.markers:
            side.publish(ros.MARKERS, ros.marker_array(self.markers))

    # -- ROS -> mesh -------------------------------------------------------------------------

    def _on_wheel_rate(self, command: WheelRate) -> None:
        self.held[command.side] = command.rate
        self.twist_until_ns = None
        self._send()

    def _on_twist(self, twist: BodyTwist) -> None:
        info = self._nominal()
        if info is None:
            self.log.warning("/cmd_vel before the sim answers sim/info: ignored")
            return
        nominal = WheelGeometry(info.nominal.radius, info.nominal.radius, info.nominal.separation)
        self.held = list(limited_wheel_rates(nominal, twist.v, twist.omega, self.max_wheel_rate))
        self.twist_until_ns = max(self.newest_ns, 0) + ros.CMD_VEL_TIMEOUT_NS
        self._send()

    def _nominal(self) -> SimInfo | None:
        if self.geometry is None:
            try:
                self.geometry = self.bus.request(self.keys.sim_info, None, SimInfo, timeout=2.0)
            except RequestError:
                return None
        return self.geometry

    def _send(self) -> None:
        """The held rates on `cmd/wheels`, stamped with the newest tick; a zero pair once."""
        self.command_pub.put(WheelCommand(left=self.held[0], right=self.held[1], stamp_ns=max(self.newest_ns, 0)))
        self.driving = self.held != [0.0, 0.0]

    def mark_now(self) -> None:
        """`/mark_position`: a marker at the newest tick (called on the ROS thread; waits)."""
        if self.newest_ns < 0:
            raise RequestError("no tick from the sim yet")
        self.bus.request(self.keys.markers_mark, MarkRequest(stamp_ns=self.newest_ns, label="ros2 mark_position"),
                         Marker, timeout=MARK_REPLY_TIMEOUT_S)

    # -- mesh -> ROS -------------------------------------------------------------------------

    def _on_state(self, batch: StateBatch) -> None:
        if batch.epoch != self.epoch:
            self.epoch, self.newest_ns, self.geometry = batch.epoch, -1, None
        side = self.side
        if side is not None and self.described != batch.epoch:
            self._describe()
        for i, stamp in enumerate(batch.stamp_ns):
            if stamp <= self.newest_ns:
                continue  # published again by a waiting sim
            self.newest_ns = stamp
            if side is not None:
                side.publish(ros.CLOCK, ros.clock(stamp))
                side.publish(ros.JOINT_STATES, ros.joint_state(stamp, (batch.left_position[i], batch.right_position[i]),
                                                               (batch.left_velocity[i], batch.right_velocity[i])))
                side.publish(ros.GROUND_TRUTH, ros.ground_truth(stamp, batch.x[i], batch.y[i], batch.theta[i],
                                                                batch.v[i], batch.omega[i]))
        if self.twist_until_ns is not None and self.newest_ns >= self.twist_until_ns:
            self.held, self.twist_until_ns = [0.0, 0.0], None  # cmd_vel_timeout: stop
            self._send()
        elif self.driving:
            self._send()  # held: the sim's command timeout must not stop it

    def _describe(self) -> None:
        """Ask the sim for its geometry, without waiting (the node thread streams on): the
        answer puts the robot of this run on the latched topics (`_on_description`)."""
        if self.describing or time.monotonic() < self.describe_after:
            return
        self.describing = True
        self.bus.request_async(self.keys.sim_info, None, SimInfo, self.inbox, DESCRIBE_TAG, timeout=DESCRIBE_TIMEOUT_S)

    def _on_description(self, answer: Answer) -> None:
        if answer.tag != DESCRIBE_TAG:
            return
        self.describing = False
        info = answer.message
        if info is None or info.epoch != self.epoch or self.side is None:  # asked again, at most once a second
            self.describe_after = time.monotonic() + DESCRIBE_RETRY_S
            return
        self.geometry = info
        self.side.publish(ros.ROBOT_DESCRIPTION, ros.robot_description(info))
        self.side.publish(ros.TF_STATIC, ros.static_transforms(info, max(self.newest_ns, 0)))
        self.described = info.epoch

    def _on_odometry(self, batch: OdometryBatch) -> None:
        if self.side is None:
            return
        rows = [row for row in odometry_rows(batch) if row.stamp_ns > self.newest_odom_ns]
        for row in rows:
            self.side.publish(ros.ODOM, ros.odometry(row))
        if rows:
            self.newest_odom_ns = rows[-1].stamp_ns
            self.side.publish(ros.TF, ros.tf_message([ros.odom_transform(row) for row in rows]))

    def _on_marker(self, marker: Marker) -> None:
        if any(m.index == marker.index for m in self.markers):
            return
        self.markers.append(marker)
        if self.side is not None:
            self.side.publish(ros.MARKERS, ros.marker_array(self.markers))
