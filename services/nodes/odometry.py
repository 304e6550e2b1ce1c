"""`wheelmesh odometry`: wheel encoder positions in, pose + twist + odom->base_link out.

Integrates each row of the sim's `state` batches on the exact arc
(shared/core/kinematics.py) with the believed geometry (nominal, or `--params
calibration.toml`) and answers each batch with one `odom/batch` of the same rows, the
newest also on `odom` and `tf/odom/base_link`. Rows a closed loop asked to be woken for
(`@lockstep/state`) are answered at once on `@lockstep/odom`, and again in the next
`odom/batch`. It needs nothing from the sim's future, so
it is no lockstep participant: a passive consumer (congestion control BLOCK gives the
back-pressure). Queryables: `odom/reset` (to zero or a given pose, from a given stamp on)
and `odom/pose` (the latest).

Restarts: every `odom/batch` carries the odometry's whole state after its last row
(pose, distance, the encoder baseline, the newest row, the sim's epoch:
`OdometryBatch.resume`), and the services that follow the odometry keep the newest
(shared/mesh/odometry_resume.py). At its first state batch a (re)started odometry takes
the newest of that state (`odom/resume`) and its `--checkpoint FILE` if it has one
(written at most every CHECKPOINT_PERIOD_S and when it stops); with neither it starts
from its initial pose at a run's first tick, or later while the robot has not moved yet.
When the first row it gets does not follow the state's (or any row does not follow the
one before), it asks the sim for the
rows in between (`sim/history`, shared/mesh/batch_history.py) and integrates them exactly
as it would have; rows the sim no longer has are integrated as one arc and counted as
missed. With nothing to go on it publishes no pose: it says so and waits for
`odom/reset`. It keeps its own recent batches for `odom/history`. A new sim epoch (the
sim restarted: stamps and encoders from zero) keeps the pose and takes the next row as
the new encoder baseline.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from collections import deque
from pathlib import Path

import msgspec

from shared.contract.keys import Keys
from shared.contract.messages import (
    BASE_FRAME,
    ODOM_FRAME,
    HistoryRequest,
    Odometry,
    OdometryBatch,
    OdometryState,
    ResetRequest,
    StateBatch,
    Transform,
    reset_pose_problem,
    yaw_to_quaternion,
)
from shared.contract.params import ParamsError, RobotParams, load_params
from shared.core.covariance import pose_covariance_6x6, twist_covariance_6x6
from shared.core.kinematics import ArcOdometry, ArcState
from shared.mesh.batch_history import BatchHistory, fetch_history
from shared.mesh.bus import BadRequest, Bus, RequestError, encode
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments
from shared.mesh.odometry_resume import newest_state
from shared.mesh.sim_epoch import EpochCheck

JOINTS = ("left_wheel_joint", "right_wheel_joint")
CHECKPOINT_PERIOD_S = 0.05  # wall s between checkpoint writes, at most
STILL_M = 1e-3  # m and rad: a robot that moved less since its run's first tick has not moved
START_RETRY_S = 2.0  # wall s between looks for a state to resume from, while there is none
CATCH_UP_PATIENCE_S = 30.0  # wall s the missed rows are asked for again (the mission names a world held 30 s)
# Encoder rows kept to integrate again after a reset from an earlier stamp (see `_reset`):
# 10 s of sim time at 60 Hz, far more than a reset's request is ever late.
RECENT_ENCODER_ROWS = 600


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="believed robot geometry: a calibration file or 'nominal' (default)")
    parser.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                        help="keep the state here and continue from it when restarted")
    parser.add_argument("--initial-pose", default=None, metavar="X,Y,THETA",
                        help="where the robot starts, m and rad (default the origin; a fleet's robots start apart)")


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        raise ConfigError(str(exc)) from exc
    initial = parse_pose(args.initial_pose) if args.initial_pose else ResetRequest()
    checkpoint = load_checkpoint(args.checkpoint) if args.checkpoint else None
    with ServiceContext(args, "odometry") as ctx:
        OdometryService(ctx.bus, ctx.keys, ctx.stop, params, checkpoint_path=args.checkpoint,
                        resume=checkpoint, initial=initial).run()
    return 0


def parse_pose(text: str) -> ResetRequest:
    """`X,Y,THETA` as a pose, checked as a reset's is."""
    try:
        x, y, theta = (float(value) for value in text.split(","))
    except ValueError:
        raise ConfigError(f"--initial-pose {text!r}: expected X,Y,THETA (m, m, rad)") from None
    pose = ResetRequest(x=x, y=y, theta=theta)
    if problem := reset_pose_problem(pose):
        raise ConfigError(f"--initial-pose: {problem}")
    return pose


def load_checkpoint(path: Path) -> OdometryState | None:
    """The checkpoint in `path`; None if there is none (a first start)."""
    try:
        return msgspec.json.decode(path.read_bytes(), type=OdometryState)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ConfigError(f"cannot read --checkpoint {path}: {exc.strerror}") from exc
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise ConfigError(f"--checkpoint {path} is not an odometry checkpoint: {exc}") from exc


class OdometryService(Node):
    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, params: RobotParams, *,
                 checkpoint_path: Path | None = None, resume: OdometryState | None = None,
                 initial: ResetRequest | None = None):
        """`initial`: the pose it starts from (not used when it resumes from `resume`)."""
        super().__init__("odometry", bus, keys, stop)
        self.odometry = ArcOdometry(params.geometry, k_left=params.k_left, k_right=params.k_right)
        if initial is not None:
            self.odometry.reset(initial.x, initial.y, initial.theta)
        self.uncertain = params.k_left > 0.0 or params.k_right > 0.0  # a covariance is propagated
        self.latest: Odometry | None = None
        self.last_stamp_ns = -1  # the newest row integrated (or skipped by a reset)
        self.last_tick: int | None = None
        self.recent_encoders: deque[tuple[int, float, float]] = deque(maxlen=RECENT_ENCODER_ROWS)
        self.epoch: int | None = None  # the sim run of the rows so far
        self.checkpoint_path = checkpoint_path
        self.checkpoint_due = 0.0  # wall time (time.monotonic()) of the next checkpoint write
        self.history = BatchHistory(OdometryBatch)  # the recent `odom/batch`es, for `odom/history`
        # Where the pose comes from is decided at the first state batch (`_start`): the
        # checkpoint, the mesh's newest state, the sim's whole run, or a reset to wait for.
        self.checkpoint = resume
        self.started = False
        self.waiting_for_reset = False
        self.next_start_try = 0.0  # wall time (time.monotonic())
        self.odom_pub = bus.publisher(keys.odom)
        self.batch_pub = bus.publisher(keys.odom_batch)
        self.tf_pub = bus.publisher(keys.tf_odom_base_link)
        self.woken_pub = bus.publisher(keys.lockstep_odom)
        # Rows sent at once on `@lockstep/odom`, not yet in an `odom/batch` (see `_on_woken_state`).
        self.unbatched: list[OdometryBatch] = []
        self.epochs = EpochCheck(bus, keys)  # a new epoch is checked before the encoders are re-baselined for it
        self.subscribe_keyed(keys.state, StateBatch, self._route_state)
        self.subscribe_keyed(keys.lockstep_state, StateBatch, self._route_state)
        self.serve(keys.odom_reset, ResetRequest, self._reset)
        self.serve_read(keys.odom_pose, None, self._pose)
        self.serve_read(keys.odom_history, HistoryRequest, self.history.answer, rows=lambda batch: len(batch.stamp_ns),
                        estimate=self.history.rows_after)
        self.serve_stats()
        g = params.geometry
        self.log.info("geometry: radius_left %.5f m, radius_right %.5f m, separation %.5f m (%s); "
                      "k_left %.3g m, k_right %.3g m", g.radius_left, g.radius_right, g.separation, params.method,
                      params.k_left, params.k_right)

    def _resume(self, c: OdometryState, source: str) -> None:
        self.odometry.restore(ArcState(c.x, c.y, c.theta, c.v, c.omega, c.distance, c.baseline, c.covariance))
        self.epoch, self.last_stamp_ns = c.epoch, c.last_stamp_ns
        self.last_tick = c.last_tick if c.last_tick >= 0 else None  # none yet: no gap to fetch before the next
        self.log.info("resumed from %s at sim time %.3f s (tick %d): (%.4f, %.4f, %.4f), %.3f m", source,
                      c.last_stamp_ns * 1e-9, c.last_tick, c.x, c.y, self.odometry.heading, c.distance)

    def _start(self, batch: StateBatch) -> bool:
        """Decide where the pose comes from, at the first state batch; False while there is
        nothing to go on (it publishes no made-up pose: a reset starts it, or a keeper that
        answers later: asked again every START_RETRY_S)."""
        if self.waiting_for_reset and time.monotonic() < self.next_start_try:
            return False
        checkpoint = self.checkpoint
        try:
            kept = newest_state(self.bus, self.keys, batch.epoch)
        except RequestError as exc:  # no keeper reachable is no state kept
            self.log.warning("could not ask for the odometry state the mesh keeps: %s", exc)
            kept = None
        if checkpoint is not None and checkpoint.epoch == batch.epoch and (
                kept is None or checkpoint.last_stamp_ns >= kept.last_stamp_ns):
            self._resume(checkpoint, "the checkpoint")
        elif kept is not None:
            self._resume(kept, "the state the mesh keeps (odom/resume)")
        elif checkpoint is not None:
            self._resume(checkpoint, "the checkpoint of an earlier sim run")  # then kept as the sim restarts
        elif batch.tick[0] > 0 and not self._still_at_the_start(batch):
            self.epoch = batch.epoch  # the run a reset will apply to
            self.next_start_try = time.monotonic() + START_RETRY_S
            if not self.waiting_for_reset:
                self.waiting_for_reset = True
                self.log.warning("nothing to resume from (no --checkpoint of this sim run, no odom/resume answer) "
                                 "and the robot has moved: publishing nothing until odom/reset")
            return False
        self.started, self.waiting_for_reset = True, False
        return True

    def _still_at_the_start(self, batch: StateBatch) -> bool:
        """Joined a run under way with nothing kept: the initial pose is no guess while the
        robot has not moved since the run's first tick (the sim's history says so; e.g. an
        odometry started after a paced sim). Integrating the rows since is no answer once it
        has moved: a reset or a fresh world's encoders are not in them."""
        try:
            rows = fetch_history(self.bus, self.keys.sim_history, StateBatch, -1, batch.stamp_ns[0])
        except RequestError as exc:
            self.log.warning("could not fetch the sim's history: %s", exc)
            return False
        if not rows or rows[0].tick[0] != 0 or rows[0].epoch != batch.epoch:
            return False
        x, y, theta = rows[0].x[0], rows[0].y[0], rows[0].theta[0]
        for earlier in (*rows, batch):
            for i in range(len(earlier.stamp_ns)):
                if max(abs(earlier.x[i] - x), abs(earlier.y[i] - y), abs(earlier.theta[i] - theta)) > STILL_M:
                    return False
        self.epoch = batch.epoch
        self.log.info("joined a run under way whose robot has not moved since its first tick: from the initial pose")
        return True

    def _route_state(self, key: str, batch: StateBatch) -> None:
        (self._on_woken_state if key == self.keys.lockstep_state else self._on_state)(batch)

    def _on_state(self, batch: StateBatch) -> None:
        """A `state` batch: its new rows, with those sent at once before, as one `odom/batch`,
        the newest also on `odom` and `tf/odom/base_link`."""
        outs = self._new_rows(batch)
        if outs is None or not (outs or self.unbatched):
            return  # refused, or rows we have (published again, or from before a reset's stamp)
        if self.unbatched:
            for out in outs:
                self.history.add(out, encode(out))
            self.batch_pub.put(_joined([*self.unbatched, *outs], self._state()))
            self.unbatched.clear()
        else:
            for out in outs:  # each as published, kept for odom/history
                self.history.add(out, self.batch_pub.put(out))
        self._publish_latest(self.last_stamp_ns)
        if time.monotonic() >= self.checkpoint_due:
            self._write_checkpoint()

    def _on_woken_state(self, batch: StateBatch) -> None:
        """An `@lockstep/state` batch (rows a closed loop asked to be woken for): its new
        rows at once on `@lockstep/odom`, and in the next `odom/batch` (at batch rate)."""
        outs = self._new_rows(batch)
        for out in outs or []:
            self.history.add(out, self.woken_pub.put(out))
            self.unbatched.append(out)

    def _new_rows(self, batch: StateBatch) -> list[OdometryBatch] | None:
        """The odometry of the rows of `batch` not integrated yet, after those missing
        before them (fetched); None for a batch refused or while there is no start."""
        if batch.joints[:2] != list(JOINTS):
            self.bus.count_malformed("state (wheel joints)", f"joints {batch.joints}, expected {JOINTS}")
            return None
        if not self.started and not self._start(batch):
            return None
        if batch.epoch != self.epoch:
            if self.epoch is not None and not self.epochs.confirmed(batch.epoch):
                # A claim that the sim restarted that no simulator answers for: the baseline stays.
                self.bus.count_malformed("state (unconfirmed epoch)", f"epoch {batch.epoch}: no simulator answers "
                                         f"for it (following {self.epoch})")
                return None
            self._new_epoch(batch.epoch)
        fresh = [i for i, stamp in enumerate(batch.stamp_ns) if stamp > self.last_stamp_ns]
        if not fresh:
            return []  # rows we have (published again), or from before a reset's stamp
        outs = []
        # Rows are missing only before a batch whose first row is new (one that also holds
        # rows we have, or rows before a reset's stamp, follows on from them).
        if fresh[0] == 0 and self.last_tick is not None and batch.tick[0] > self.last_tick + 1:
            outs += self._catch_up(batch.stamp_ns[0])
        out = self._integrate(batch)
        return outs + [out] if out is not None else outs

    def _catch_up(self, before_stamp_ns: int) -> list[OdometryBatch]:
        """Rows are missing before this batch (we were restarted, or a link was down): ask
        the sim for them, again while it does not answer (after a silent cut the link to it
        can take seconds to reopen, while its history still holds the rows); what it no
        longer has is integrated as one arc, and counted."""
        try:
            missed = fetch_history(self.bus, self.keys.sim_history, StateBatch, self.last_stamp_ns, before_stamp_ns,
                                   patience=CATCH_UP_PATIENCE_S)
        except RequestError as exc:
            self.log.warning("could not fetch the missing rows: %s", exc)
            missed = []
        outs = [out for batch in missed if (out := self._integrate(batch)) is not None]
        self.log.info("caught up on %d row(s) before sim time %.3f s", sum(len(b.stamp_ns) for b in missed),
                      before_stamp_ns * 1e-9)
        return outs

    def _integrate(self, batch: StateBatch) -> OdometryBatch | None:
        """Every row of `batch` newer than the newest integrated, as one batch of rows
        (with the state after its last); None if no row was new."""
        out = OdometryBatch(stamp_ns=[], x=[], y=[], theta=[], v=[], omega=[], distance=[])
        o = self.odometry
        for i, stamp in enumerate(batch.stamp_ns):
            if stamp <= self.last_stamp_ns:
                continue
            left, right = batch.left_position[i], batch.right_position[i]
            if not (math.isfinite(left) and math.isfinite(right)):
                self.bus.count_malformed("state (non-finite wheel position)", f"({left}, {right}) at {stamp}")
                continue
            tick = batch.tick[i]
            if self.last_tick is not None and tick > self.last_tick + 1 and o.has_baseline:
                self.bus.count_missed("state rows (integrated as one arc)", tick - self.last_tick - 1)
            self.last_stamp_ns, self.last_tick = stamp, tick
            o.update(stamp, left, right)
            self.recent_encoders.append((stamp, left, right))
            for column, value in ((out.stamp_ns, stamp), (out.x, o.x), (out.y, o.y), (out.theta, o.heading),
                                  (out.v, o.v), (out.omega, o.omega), (out.distance, o.distance)):
                column.append(value)
            if self.uncertain:
                out.pose_covariance.append(tuple(o.covariance.pose))
        if not out.stamp_ns:
            return None
        out.resume = self._state()
        return out

    def _batch_the_unbatched(self) -> None:
        """The rows sent at once and in no `odom/batch` yet, as one (before a reset, or the
        rows of a new sim run, whose stamps start again at zero)."""
        if self.unbatched:
            self.batch_pub.put(_joined(self.unbatched, self.unbatched[-1].resume))
            self.unbatched.clear()

    def _new_epoch(self, epoch: int) -> None:
        if self.epoch is not None:
            self.log.warning("the simulator restarted (epoch %d, was %d): keeping the pose, encoders from zero",
                             epoch, self.epoch)
            self._batch_the_unbatched()
            self.odometry.rebaseline()
            self.last_stamp_ns, self.last_tick = -1, None
            self.recent_encoders.clear()
        self.epoch = epoch

    def _state(self) -> OdometryState:
        """What a restarted odometry needs to continue from here (OdometryState)."""
        state = self.odometry.snapshot()
        return OdometryState(epoch=self.epoch or 0, last_stamp_ns=self.last_stamp_ns,
                             last_tick=-1 if self.last_tick is None else self.last_tick, x=state.x, y=state.y,
                             theta=state.theta, v=state.v, omega=state.omega, distance=state.distance,
                             baseline=state.baseline, covariance=state.covariance)

    def _write_checkpoint(self) -> None:
        if self.checkpoint_path is None or self.epoch is None:
            return
        # Written aside and renamed: a reader (a restart after SIGKILL) sees the old or the new file whole.
        temporary = self.checkpoint_path.with_name(self.checkpoint_path.name + ".tmp")
        try:
            temporary.write_bytes(msgspec.json.encode(self._state()))
            os.replace(temporary, self.checkpoint_path)
        except OSError as exc:  # a full disk: the mesh keeps the state as well (odom/resume)
            self.log.error("cannot write the checkpoint %s: %s", self.checkpoint_path, exc.strerror)
        self.checkpoint_due = time.monotonic() + CHECKPOINT_PERIOD_S

    def on_stop(self) -> None:
        self._write_checkpoint()

    def _publish_latest(self, stamp_ns: int) -> None:
        o = self.odometry
        quaternion = yaw_to_quaternion(o.theta)
        self.latest = Odometry(
            stamp_ns=stamp_ns, x=o.x, y=o.y, theta=o.heading, quaternion=quaternion,
            v=o.v, omega=o.omega, distance=o.distance,
            pose_covariance=pose_covariance_6x6(o.covariance.pose),
            twist_covariance=twist_covariance_6x6(o.covariance.twist),
        )
        self.odom_pub.put(self.latest)
        self.tf_pub.put(Transform(
            stamp_ns=stamp_ns, parent_frame=ODOM_FRAME, child_frame=BASE_FRAME,
            translation=(o.x, o.y, 0.0), rotation=quaternion,
        ))

    def _reset(self, request: ResetRequest) -> Odometry:
        if problem := reset_pose_problem(request):
            raise BadRequest(problem)
        self.odometry.reset(request.x, request.y, request.theta)
        if request.after_stamp_ns is not None:
            # From this stamp on, whatever is still on its way from before: deterministic.
            self.last_stamp_ns = max(self.last_stamp_ns, request.after_stamp_ns)
            # Rows after the stamp that came before the reset (the sim stepped on before a
            # mission's hold took, on a busy machine: measured 1 lockstep run in ~10 under
            # load, its pose then a tick's motion short) are integrated again from the
            # reset's pose, as if it had come first: the pose does not depend on that timing.
            again = [row for row in self.recent_encoders if row[0] > request.after_stamp_ns]
            for stamp, left, right in again:
                self.odometry.update(stamp, left, right)
            if again:
                self.log.info("%d row(s) after the reset's stamp had come first: integrated again from it", len(again))
        if not self.started:
            self.started, self.waiting_for_reset = True, False
            self.last_tick = None  # rows from here on, with no gap to fetch before them
        self.log.info("odometry reset to (%.3f, %.3f, %.3f)%s", request.x, request.y, request.theta,
                      "" if request.after_stamp_ns is None else f" after {request.after_stamp_ns * 1e-9:.3f} s")
        self._batch_the_unbatched()  # what went out at once before the reset, in an odom/batch before its state
        self._publish_latest(max(self.last_stamp_ns, 0))
        if self.epoch is not None:  # the reset's state, for whoever keeps it (no rows: not in the history)
            self.batch_pub.put(OdometryBatch(stamp_ns=[], x=[], y=[], theta=[], v=[], omega=[], distance=[],
                                             resume=self._state()))
        self._write_checkpoint()
        return self.latest

    def _pose(self, _request: None) -> Odometry:
        if self.waiting_for_reset:
            raise BadRequest("no pose: nothing to resume from, waiting for odom/reset")
        if self.latest is None:
            raise BadRequest("no state received yet")
        return self.latest


def _joined(batches: list[OdometryBatch], resume: OdometryState) -> OdometryBatch:
    """Batches of consecutive rows as one, with the state after the last."""
    return OdometryBatch(
        stamp_ns=[v for b in batches for v in b.stamp_ns], x=[v for b in batches for v in b.x],
        y=[v for b in batches for v in b.y], theta=[v for b in batches for v in b.theta],
        v=[v for b in batches for v in b.v], omega=[v for b in batches for v in b.omega],
        distance=[v for b in batches for v in b.distance],
        pose_covariance=[v for b in batches for v in b.pose_covariance], resume=resume)
