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
follows `/clock` F times faster than real time, as under Gazebo, and a ROS command
applies from the tick it reaches the sim at. With `--lockstep` (a lockstep sim, no
wheelmesh controller) the bridge is a lockstep participant: time stays at its tick until
a ROS node drives (a publisher on a command topic and a subscriber of `/clock`), then
each tick is held for the ROS side's answers (answer_window.py), and the wheel rates go
in the bridge's promises from the stamp of the `/clock` they answered: a node that
answers within the window gives the same run at any pace and load. A wheelmesh
controller's promised rates win over `cmd/wheels`: to drive from ROS, run the mesh
without it (`wheelmesh up --ros2 --without controller`).

Threads: rclpy spins on a thread of its own; its callbacks only put events into this
node's inbox (and the service waits for its marker), and the node's thread publishes.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass

from services.nodes.ros2_bridge.answer_window import DEFAULT_BOUND_S, DEFAULT_MORE_S, DEFAULT_QUIET_S, AnswerWindow
from shared.contract import ros2_topics as ros
from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_REPLY_TIMEOUT_S,
    CommandSegment,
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
from shared.core.timebase import Timebase
from shared.mesh.bus import Answer, Bus, RequestError
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments

DESCRIBE_RETRY_S = 1.0
DESCRIBE_TIMEOUT_S = 2.0
DESCRIBE_TAG = "describe"
INSTALL_HINT = "the ROS 2 bridge needs the ros2 extra: uv sync --extra ros2"
HOLD_EVERY_S = 0.5  # wall s: the hold until a ROS node drives is said again (one sent as a link came up may be lost)
# Wall s time stays still once a ROS node drives, before it runs: a node is seen (its
# publishers, its /clock subscription) before it spins; a /clock it has not taken when the
# next comes is replaced in its reader (depth 1), so its timers would fire at ticks that
# depend on when it started.
START_AFTER_S = 1.0
LOCKSTEP_SWITCH_INTERVAL_S = 0.0005


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--ros-namespace", default="", help="the ROS node's namespace (default: none)")
    parser.add_argument("--max-wheel-rate", type=float, default=WheelLimits.max_rate,
                        help="rad/s: /cmd_vel is scaled down to it, its curvature kept (the sim's own limit)")
    parser.add_argument("--lockstep", action="store_true",
                        help="take part in a lockstep sim's barrier (run without a wheelmesh controller): time waits "
                             "for a ROS node that drives, then each tick for its answers; deterministic")
    parser.add_argument("--answer-quiet-ms", type=float, default=DEFAULT_QUIET_S * 1e3, metavar="MS",
                        help="with --lockstep: wall ms each tick waits for a first answer from ROS after its /clock "
                             f"(default {DEFAULT_QUIET_S * 1e3:g})")
    parser.add_argument("--answer-more-ms", type=float, default=DEFAULT_MORE_S * 1e3, metavar="MS",
                        help="with --lockstep: wall ms a tick waits for more after each answer "
                             f"(default {DEFAULT_MORE_S * 1e3:g})")
    parser.add_argument("--answer-bound-ms", type=float, default=DEFAULT_BOUND_S * 1e3, metavar="MS",
                        help=f"with --lockstep: the most wall ms one tick waits (default {DEFAULT_BOUND_S * 1e3:g})")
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
    if not (0 < args.answer_quiet_ms <= args.answer_bound_ms <= 60_000 and 0 < args.answer_more_ms <= 60_000):
        raise ConfigError("--answer-quiet-ms, --answer-more-ms, --answer-bound-ms: each above 0, quiet at most the "
                          "bound, the bound at most 60000")
    window = AnswerWindow(args.answer_quiet_ms * 1e-3, args.answer_more_ms * 1e-3,
                          args.answer_bound_ms * 1e-3) if args.lockstep else None
    if window is not None:
        # rclpy's executor threads hand the answers over under the GIL, which a busy thread
        # keeps for the switch interval (5 ms by default): at 0.5 ms a command reached the
        # bridge 1.0-6.1 ms after the node published it, against 1.1-21.7 ms (a lap each).
        sys.setswitchinterval(LOCKSTEP_SWITCH_INTERVAL_S)
    try:
        from services.nodes.ros2_bridge.ros_side import RosSide
    except ImportError as exc:
        raise ConfigError(f"{INSTALL_HINT} ({exc})") from exc
    with ServiceContext(args, "ros2") as ctx:
        bridge = Ros2Bridge(ctx.bus, ctx.keys, ctx.stop, max_wheel_rate=args.max_wheel_rate, window=window)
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
    at: float = 0.0  # monotonic s ROS handed it over (lockstep: which tick's window it came in)


@dataclass(frozen=True)
class BodyTwist:
    """A `/cmd_vel` from ROS: forward speed (m/s) and yaw rate (rad/s)."""

    v: float
    omega: float
    at: float = 0.0  # as WheelRate's


@dataclass(frozen=True)
class RosAnswer:
    """Something other than a wheel rate came from ROS (a `/mark_position`), in lockstep."""

    what: str
    at: float


class Ros2Bridge(Node):
    """The mesh half: what ROS sends becomes `cmd/wheels` and marks, what the mesh streams
    goes to `side` (RosSide, or a test's recorder of calls)."""

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, *, max_wheel_rate: float = WheelLimits.max_rate,
                 window: AnswerWindow | None = None):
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
        # Lockstep (`window` given): the bridge promises the sim each tick once the ROS side
        # has answered it, with the wheel rates ROS asked for; woken at every tick.
        self.window = window
        self.lockstep: LockstepParticipant | None = None
        self.timebase: Timebase | None = None
        self.newest_tick = -1
        self.ros_driving = False  # a ROS node drives: time runs
        self.driver_seen: float | None = None  # monotonic s a ROS node that drives was first seen
        self.next_hold = 0.0  # monotonic s the hold until then is said again
        self.late_said = False
        if window is not None:
            self.on(RosAnswer, self._on_ros_answer)
            self.subscribe(keys.lockstep_state, StateBatch, self._on_state)
            self.lockstep = LockstepParticipant(bus, keys, "ros2")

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
        self._answered("a wheel rate", command.at)
        self.held[command.side] = command.rate
        self.twist_until_ns = None
        self._send()

    def _on_twist(self, twist: BodyTwist) -> None:
        self._answered("a /cmd_vel", twist.at)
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
        """The held rates on `cmd/wheels`, stamped with the newest tick; a zero pair once.
        In lockstep the promises carry them instead."""
        if self.window is None:
            self.command_pub.put(WheelCommand(left=self.held[0], right=self.held[1], stamp_ns=max(self.newest_ns, 0)))
        self.driving = self.held != [0.0, 0.0]

    def mark_now(self) -> None:
        """`/mark_position`: a marker at the newest tick (called on the ROS thread; waits)."""
        if self.newest_ns < 0:
            raise RequestError("no tick from the sim yet")
        if self.window is not None:
            self.inbox.put(RosAnswer("a /mark_position", time.monotonic()))  # the tick waits for it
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
            self.newest_ns, self.newest_tick = stamp, batch.tick[i]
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
        if self.window is not None and self.ros_driving and self.window.stamp_ns != self.newest_ns \
                and batch.stamp_ns[-1] == self.newest_ns:
            self.window.open(self.newest_ns, time.monotonic())

    # -- lockstep ----------------------------------------------------------------------------

    def _on_ros_answer(self, answer: RosAnswer) -> None:
        self._answered(answer.what, answer.at)

    def _answered(self, what: str, at: float) -> None:
        """Something came from ROS at `at`: in lockstep, the held tick waits for more, or it came late."""
        if self.window is None or not self.ros_driving:
            return
        if self.window.answer(at):
            return
        self.bus.count_malformed("ros2 (late answers)", f"{what} after its tick's window")  # each, in ros2/stats
        if not self.late_said:  # the line once; the count and the stop line say the rest
            self.late_said = True
            self.log.warning("%s came after its tick's answer window: it takes effect from the next tick, and "
                             "this run may differ from another; the windows wait %.1f ms for a first answer from "
                             "now on (--answer-quiet-ms; late answers are counted in ros2/stats)", what,
                             self.window.quiet_s * 1e3)

    def next_wait_s(self) -> float:
        wait = None if self.window is None else self.window.wait_s(time.monotonic())
        return self.POLL_S if wait is None else min(wait, self.POLL_S)

    def after_event(self) -> None:
        if self.window is None or self.newest_tick < 0:
            return
        if not self.ros_driving:
            self._wait_for_a_ros_driver()
            return
        now = time.monotonic()
        if not self.window.due(now):
            return
        self.handle_pending()  # answers that came before the window's end, still queued behind other events
        stamp = self.window.close_due(now)
        if stamp is not None and stamp == self.newest_ns:
            self._promise_next()

    def _wait_for_a_ros_driver(self) -> None:
        """Time stays at the bridge's tick (a pause, said again every HOLD_EVERY_S) until a
        ROS node drives; then that tick's rows go out again, for the node's first /clock."""
        now = time.monotonic()
        if self.driver_seen is None and self.side is not None and self.side.driver_present():
            self.driver_seen = now
        if self.driver_seen is not None and now - self.driver_seen >= START_AFTER_S:
            self.ros_driving = True
            w = self.window
            self.log.info("a ROS node drives: time runs from sim time %.3f s, each tick held for its answers "
                          "(%g ms for a first, %g ms more after each, %g ms at most)", self.newest_ns * 1e-9,
                          w.quiet_s * 1e3, w.more_s * 1e3, w.bound_s * 1e3)
            self.side.publish(ros.CLOCK, ros.clock(self.newest_ns))
            self.window.open(self.newest_ns, now)
            return
        if now >= self.next_hold:
            self.next_hold = now + HOLD_EVERY_S
            self.lockstep.promise(self.newest_ns)
            self.lockstep.hold()

    def _promise_next(self) -> None:
        """The held tick answered: the sim may step it, with the rates ROS asked for from its stamp."""
        if self.timebase is None:
            info = self._nominal()
            if info is None:
                return  # asked again at the next window
            self.timebase = Timebase(info.physics_hz, info.control_hz)
        next_ns = self.timebase.tick_stamp_ns(self.newest_tick + 1)
        self.lockstep.promise(next_ns, [CommandSegment(start_ns=self.newest_ns, left=self.held[0], right=self.held[1])],
                              wake_ns=next_ns)

    def on_stop(self) -> None:
        w = self.window
        if w is not None and self.ros_driving:
            self.log.info("lockstep: %d answer(s) from ROS in their tick's window (the slowest first one %.1f ms "
                          "after its /clock), %d late; the first wait ended at %.1f ms", w.answered,
                          w.slowest_s * 1e3, w.late, w.quiet_s * 1e3)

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
