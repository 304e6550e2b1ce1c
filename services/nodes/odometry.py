"""`wheelmesh odometry`: wheel encoder positions in, pose + twist + odom->base_link out.

Integrates each row of the sim's `state` batches on the exact arc
(shared/core/kinematics.py) with the believed geometry (nominal, or `--params
calibration.toml`) and answers each batch with one `odom/batch` of the same rows, the
newest also on `odom` and `tf/odom/base_link`. It needs nothing from the sim's future, so
it is no lockstep participant: a passive consumer (congestion control BLOCK gives the
back-pressure). Queryables: `odom/reset` (to zero or a given pose, from a given stamp on)
and `odom/pose` (the latest).
"""

from __future__ import annotations

import argparse
import math
import threading

from shared.contract.keys import Keys
from shared.contract.messages import Odometry, OdometryBatch, ResetRequest, StateBatch, Transform, yaw_to_quaternion
from shared.contract.params import ParamsError, RobotParams, load_params
from shared.core.kinematics import ArcOdometry
from shared.mesh.bus import BadRequest, Bus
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
        self.last_stamp_ns = -1  # the newest row integrated (or skipped by a reset)
        self.odom_pub = bus.publisher(keys.odom)
        self.batch_pub = bus.publisher(keys.odom_batch)
        self.tf_pub = bus.publisher(keys.tf_odom_base_link)
        self.subscribe(keys.state, StateBatch, self._on_state)
        self.serve(keys.odom_reset, ResetRequest, self._reset)
        self.serve(keys.odom_pose, None, self._pose)
        self.serve_stats()
        g = params.geometry
        self.log.info("geometry: radius_left %.5f m, radius_right %.5f m, separation %.5f m (%s)",
                      g.radius_left, g.radius_right, g.separation, params.method)

    def _on_state(self, batch: StateBatch) -> None:
        if batch.joints[:2] != list(JOINTS):
            self.bus.count_malformed("state (wheel joints)", f"joints {batch.joints}, expected {JOINTS}")
            return
        out = OdometryBatch(stamp_ns=[], x=[], y=[], theta=[], v=[], omega=[], distance=[])
        o = self.odometry
        for i, stamp in enumerate(batch.stamp_ns):
            if stamp <= self.last_stamp_ns:
                continue  # a row we have (published again), or from before a reset's stamp
            left, right = batch.left_position[i], batch.right_position[i]
            if not (math.isfinite(left) and math.isfinite(right)):
                self.bus.count_malformed("state (non-finite wheel position)", f"({left}, {right}) at {stamp}")
                continue
            self.last_stamp_ns = stamp
            o.update(stamp, left, right)
            for column, value in ((out.stamp_ns, stamp), (out.x, o.x), (out.y, o.y), (out.theta, o.heading),
                                  (out.v, o.v), (out.omega, o.omega), (out.distance, o.distance)):
                column.append(value)
        if out.stamp_ns:
            self.batch_pub.put(out)
            self._publish_latest(out.stamp_ns[-1])

    def _publish_latest(self, stamp_ns: int) -> None:
        o = self.odometry
        quaternion = yaw_to_quaternion(o.theta)
        self.latest = Odometry(
            stamp_ns=stamp_ns, x=o.x, y=o.y, theta=o.heading, quaternion=quaternion,
            v=o.v, omega=o.omega, distance=o.distance,
        )
        self.odom_pub.put(self.latest)
        self.tf_pub.put(Transform(
            stamp_ns=stamp_ns, parent_frame="odom", child_frame="base_link",
            translation=(o.x, o.y, 0.0), rotation=quaternion,
        ))

    def _reset(self, request: ResetRequest) -> Odometry:
        if not all(math.isfinite(value) for value in (request.x, request.y, request.theta)):
            raise BadRequest(f"reset pose must be finite, got ({request.x}, {request.y}, {request.theta})")
        self.odometry.reset(request.x, request.y, request.theta)
        if request.after_stamp_ns is not None:
            # From this stamp on, whatever is still on its way from before: deterministic.
            self.last_stamp_ns = max(self.last_stamp_ns, request.after_stamp_ns)
        self.log.info("odometry reset to (%.3f, %.3f, %.3f)%s", request.x, request.y, request.theta,
                      "" if request.after_stamp_ns is None else f" after {request.after_stamp_ns * 1e-9:.3f} s")
        self._publish_latest(max(self.last_stamp_ns, 0))
        return self.latest

    def _pose(self, _request: None) -> Odometry:
        if self.latest is None:
            raise BadRequest("no state received yet")
        return self.latest
