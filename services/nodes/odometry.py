"""`wheelmesh odometry`: wheel encoder positions in, pose + twist + odom->base_link out.

Integrates each `joint_states` sample on the exact arc (shared/core/kinematics.py) with
the believed geometry (nominal, or `--params calibration.toml`), publishes `odom` and
`tf/odom/base_link` for every sample, then acknowledges the tick for lockstep.
Queryables: `odom/reset` (to zero or a given pose) and `odom/pose` (the latest).
"""

from __future__ import annotations

import argparse
import math
import threading

from shared.contract.keys import Keys
from shared.contract.messages import JointStates, Odometry, ResetRequest, Transform, yaw_to_quaternion
from shared.contract.params import ParamsError, RobotParams, load_params
from shared.core.kinematics import ArcOdometry
from shared.mesh.bus import BadRequest, Bus
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.service import ConfigError, Node, ServiceContext, add_service_arguments

JOINTS = ("left_wheel_joint", "right_wheel_joint")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="believed robot geometry: a calibration file or 'nominal' (default)")


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        raise ConfigError(str(exc)) from exc
    with ServiceContext(args, "odometry") as ctx:
        OdometryService(ctx.bus, ctx.keys, ctx.stop, params).run()
    return 0


class OdometryService(Node):
    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, params: RobotParams):
        super().__init__("odometry", bus, keys, stop)
        self.odometry = ArcOdometry(params.geometry)
        self.latest: Odometry | None = None
        self.last_stamp_ns = 0
        self._joint_index: dict[tuple[str, ...], tuple[int, int]] = {}
        self.odom_pub = bus.publisher(keys.odom)
        self.tf_pub = bus.publisher(keys.tf_odom_base_link)
        self.subscribe(keys.joint_states, JointStates, self._on_joint_states)
        self.serve(keys.odom_reset, ResetRequest, self._reset)
        self.serve(keys.odom_pose, None, self._pose)
        self.serve_stats()
        self.lockstep = LockstepParticipant(bus, keys, "odometry")
        g = params.geometry
        self.log.info("geometry: radius_left %.5f m, radius_right %.5f m, separation %.5f m (%s)",
                      g.radius_left, g.radius_right, g.separation, params.method)

    def _wheel_positions(self, message: JointStates) -> tuple[float, float] | None:
        names = tuple(message.name)
        index = self._joint_index.get(names)
        if index is None:
            if not all(joint in names for joint in JOINTS) or len(message.position) != len(names):
                self.bus.count_malformed("joint_states (missing wheel joints)",
                                         f"joint_states without both {JOINTS} and matching positions")
                return None
            index = self._joint_index[names] = (names.index(JOINTS[0]), names.index(JOINTS[1]))
        left, right = message.position[index[0]], message.position[index[1]]
        if not (math.isfinite(left) and math.isfinite(right)):
            self.bus.count_malformed("joint_states (non-finite)", f"wheel positions ({left}, {right})")
            return None
        return left, right

    def _on_joint_states(self, message: JointStates) -> None:
        wheels = self._wheel_positions(message)
        if wheels is not None:
            self.odometry.update(message.stamp_ns, *wheels)
            self._publish(message.stamp_ns)
        self.lockstep.ack(message.stamp_ns)

    def _publish(self, stamp_ns: int) -> None:
        o = self.odometry
        quaternion = yaw_to_quaternion(o.theta)
        self.latest = Odometry(
            stamp_ns=stamp_ns, x=o.x, y=o.y, theta=o.heading, quaternion=quaternion,
            v=o.v, omega=o.omega, distance=o.distance,
        )
        self.last_stamp_ns = stamp_ns
        self.odom_pub.put(self.latest)
        self.tf_pub.put(Transform(
            stamp_ns=stamp_ns, parent_frame="odom", child_frame="base_link",
            translation=(o.x, o.y, 0.0), rotation=quaternion,
        ))

    def _reset(self, request: ResetRequest) -> Odometry:
        if not all(math.isfinite(value) for value in (request.x, request.y, request.theta)):
            raise BadRequest(f"reset pose must be finite, got ({request.x}, {request.y}, {request.theta})")
        self.odometry.reset(request.x, request.y, request.theta)
        self.log.info("odometry reset to (%.3f, %.3f, %.3f)", request.x, request.y, request.theta)
        self._publish(self.last_stamp_ns)
        return self.latest

    def _pose(self, _request: None) -> Odometry:
        if self.latest is None:
            raise BadRequest("no joint_states received yet")
        return self.latest
