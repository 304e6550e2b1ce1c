"""`wheelmesh recorder`: one robot's streams (with `--robots a,b,c`: every robot's) into one
Rerun recording: the sim's `state` batches, the odometry's `odom/batch` and transform, the
controller's status, the markers and the batches of any estimator of your own
(`estimate/<name>/batch`).

Open the result with `rerun runs/<timestamp>/mission.rrd`: a top-down view of the course
with the true (green) and estimated (orange) robots and trajectories, the markers and
the boxes, beside time series of the odometry error, the wheel speeds (commanded and
measured), the per-lap figures and the controller's state timeline, all on the `sim_time`
and `tick` timelines (scene.py).

Zenoh callbacks only queue the raw sample; the node's thread decodes (counted by the
bus), hands it to its robot's track (track.py: rows buffered, gaps fetched, errors,
markers) and sends the buffered rows to Rerun as columns every half second (never the
whole path again). Started late or restarted, it first fetches what the sim and the odometry
still have from before (`sim/history`, `odom/history`), so a run is recorded from its
start. A restarted recorder never truncates: it writes the next free segment
(`mission.1.rrd`, ...) with the same recording id, and `rerun mission*.rrd` opens the
segments as one recording; after a SIGKILL a segment has no footer, but what was sent
(every FLUSH_EVERY_S) is on disk and reads back. SIGINT/SIGTERM flush the last batch and
finalise the file, which then passes `rerun rrd verify`. A PNG of the two trajectories and the markers is written
beside the recording for people without the viewer (picture.py).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import rerun as rr

from services.nodes.recorder.file_room import DiskGuard, repair_in_place, verifies
from services.nodes.recorder.picture import RobotPaths, draw_trajectories, lap_figures
from services.nodes.recorder.scene import RobotScene, blueprint, log_styles, log_true_robot, log_world
from services.nodes.recorder.track import Recording, RobotTrack
from shared.contract.course import parse_leg_label
from shared.contract.keys import Keys, robot_names
from shared.contract.messages import ControllerStatus, Marker, Message, OdometryBatch, SimInfo, StateBatch, Transform
from shared.mesh.bus import Bus, RawSample, RequestError
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments, free_segment

FLUSH_EVERY_S = 0.5  # wall time between batches sent to Rerun
FINAL_FLUSH_S = 8.0  # wall s the last flush may take (a viewer sink that cannot connect would block it)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--robots", default=None, metavar="N|A,B,...",
                        help="record several robots of one world (as `wheelmesh sim --robots`; default --robot alone)")
    parser.add_argument("--save", type=Path, default=Path("mission.rrd"), help="the .rrd file to write")
    parser.add_argument("--serve", action="store_true",
                        help="also serve the recording over gRPC for a viewer to connect (`rerun --connect`)")
    parser.add_argument("--connect-viewer", metavar="URL", nargs="?", const="", default=None,
                        help="also stream to a running viewer (Rerun's --connect; renamed: --connect is Zenoh's)")
    parser.add_argument("--no-png", action="store_true", help="do not write the PNG beside the recording")


def run(args: argparse.Namespace) -> int:
    try:
        fleet = [Keys(name) for name in robot_names(args.robots, args.robot)]
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    args.robot = fleet[0].robot  # the session's own keys (its stats): the first robot's
    with ServiceContext(args, "recorder") as ctx:
        recorder = Recorder(ctx.bus, fleet, ctx.stop, args.save, serve=args.serve, viewer_url=args.connect_viewer)
        recorder.run()
        if not args.no_png and not recorder.file_stopped:  # a full disk said once is enough
            try:
                recorder.write_png(recorder.segment.with_suffix(".png"))
            except OSError as exc:  # a full disk: the recording is what matters
                recorder.log.error("cannot write %s: %s", recorder.segment.with_suffix(".png"), exc.strerror)
    if recorder.abandoned:
        # The SDK's exit hook would flush the abandoned stream and block forever: leave
        # without it, everything of ours closed and logged.
        recorder.log.info("leaving without the SDK's exit hook (a stream whose file writer failed)")
        logging.shutdown()
        os._exit(0)
    return 0


def _os_reason(exc: RuntimeError) -> str:
    """The OS's words in an SDK error ("Failed to encode LogMsg: Failed to write: No space
    left on device (os error 28)" -> "No space left on device")."""
    found = re.search(r"([^:]+) \(os error \d+\)", str(exc))
    return found.group(1).strip() if found else str(exc)


class Recorder(Node):
    POLL_S = 0.05  # wall s; the flush is checked at least this often

    def __init__(self, bus: Bus, keys: Keys | list[Keys], stop: threading.Event, path: Path, *, serve: bool = False,
                 viewer_url: str | None = None):
        fleet = [keys] if isinstance(keys, Keys) else list(keys)
        super().__init__("recorder", bus, fleet[0], stop)
        self.path = path
        self.segment = free_segment(path)  # the file this process writes: never one that exists
        self.info: SimInfo | None = None
        self.next_flush = time.monotonic() + FLUSH_EVERY_S
        scenes = ([RobotScene.of_robot(fleet[0].robot)] if len(fleet) == 1 else
                  [RobotScene.of_fleet(k.robot, index) for index, k in enumerate(fleet)])

        path.parent.mkdir(parents=True, exist_ok=True)
        # One recording id per --save path: the segments of a restarted recorder open as
        # one recording (`rerun mission.rrd mission.1.rrd ...`).
        self.run_id = f"{fleet[0].robot}-{uuid.uuid5(uuid.NAMESPACE_URL, str(path.resolve()))}"
        self.rec = rr.RecordingStream("wheelmesh", recording_id=self.run_id)
        self.abandoned: list[rr.RecordingStream] = []  # streams whose file writer failed (_stop_the_file)
        self.rec.set_log_time_enabled(False)  # sim time and tick are the timelines; wall time means nothing here
        self.viewer_sinks = [rr.GrpcServerSink()] if serve else []
        if viewer_url is not None:
            self.viewer_sinks.append(rr.GrpcSink(viewer_url) if viewer_url else rr.GrpcSink())
        self.blueprint = blueprint(scenes)
        self.disk: DiskGuard | None = DiskGuard(self.segment)  # None once the file is stopped (a full disk)
        self._open_the_file()
        names = ", ".join(k.robot for k in fleet)
        self.rec.send_recording_name(f"wheelmesh {names} {time.strftime('%Y-%m-%d %H:%M:%S')}")
        log_styles(self.rec, scenes)
        self.recording = Recording(self.rec)
        self.tracks = [RobotTrack(self.recording, bus, k, scene, self.log) for k, scene in zip(fleet, scenes,
                                                                                              strict=True)]
        # The truth's poses (on the wheel axle) and the wheels' joints, by entity.
        self.truth_entities = {scene.truth for scene in scenes}
        self.wheel_joints: dict[str, rr.urdf.UrdfJoint] = {}

        def route(track: RobotTrack, message_type: type[Message], handler: Callable[[Any], None]):
            return track, msgspec.msgpack.Decoder(message_type), handler

        # The batches carry every tick (the per-tick keys their newest rows: not followed).
        self.routes = {}
        for track in self.tracks:
            k = track.keys
            self.routes |= {
                k.state: route(track, StateBatch, track.follower.on_state),
                k.odom_batch: route(track, OdometryBatch, track.follower.on_odometry),
                k.tf_odom_base_link: route(track, Transform, track.on_transform),
                k.controller_status: route(track, ControllerStatus, track.on_status),
                k.marker_added: route(track, Marker, lambda m, track=track: self._on_marker(track, m)),
            }
        self.on(RawSample, self._on_sample)
        # The keys it records, not everything under the prefix: the sim's and the
        # odometry's per-tick keys (`clock`, `joint_states`, `ground_truth`, `odom`) repeat
        # a batch's newest row, and each delivery of one costs this process 105-160 us of
        # CPU for nothing (docs/results.md, "Deliveries per tick").
        for key in [*self.routes, *(k.estimate_batch("*") for k in fleet)]:
            bus.subscribe_raw(key, self.inbox)
        self.serve_stats()
        if not self.file_stopped:
            self.log.info("recording %s into %s", ", ".join(k.robot for k in fleet), self.segment)

    # -- the loop ----------------------------------------------------------------------------

    def after_event(self) -> None:
        for track in self.tracks:
            follower = track.follower
            if follower.gap is not None and time.monotonic() >= follower.next_gap_try:
                follower.fill_gap()
        if self.info is None:
            self._log_world()
        if time.monotonic() >= self.next_flush:
            if self.disk is not None and (short := self.disk.running_out()) is not None:
                self._stop_the_file(short)
            self._flush()
            try:
                self.rec.flush(timeout_sec=0.0)  # on its way to the file: a SIGKILL loses at most the last flush
            except RuntimeError as exc:  # the SDK's file writer died: a write failed (a disk filled by others)
                self._stop_the_file(f"cannot write the recording ({exc})", failed=True)
            self.next_flush = time.monotonic() + FLUSH_EVERY_S

    def _stop_the_file(self, why: str, *, failed: bool = False) -> None:
        """Close the file while its footer still fits (it then passes `rerun rrd verify`)
        and go on without it: to the viewer if one is connected, else nowhere (a stream
        without sinks would buffer in memory). A file whose write `failed`, or that found no
        room left, is repaired in place instead, and its stream is left alone: once the
        SDK's file writer has failed (rerun-sdk 0.41), flushing, closing or re-sinking that
        stream blocks forever (reproduced on a full tmpfs: `disconnect()` and `set_sinks()`
        never return), so it is abandoned, and the process leaves without it (`run`)."""
        self.log.error("%s: the recording %s stops here; the mesh goes on", why, self.segment)
        self.disk = None
        failed = failed or DiskGuard.full(self.segment)
        if not failed:
            try:
                self.rec.flush(timeout_sec=FINAL_FLUSH_S)
            except RuntimeError:
                failed = True
            failed = failed or DiskGuard.full(self.segment)  # the flush may have taken the rest
        cut = failed
        if failed:
            self.abandoned.append(self.rec)  # never flushed or closed again, and never collected
        else:
            if self.viewer_sinks:
                self.rec.set_sinks(*self.viewer_sinks, default_blueprint=self.blueprint)  # the file's footer
            else:
                self.rec.disconnect()  # the footer
            # The footer itself may not have fitted: others write on the same disk meanwhile
            # (the SDK then says "Failed to end log stream" and returns).
            cut = DiskGuard.full(self.segment) and not verifies(self.segment)
        if failed or not self.viewer_sinks:
            self.rec = self.recording.rec = self._fresh_stream()
        if cut:
            readable = repair_in_place(self.segment, self.run_id)
            self.log.error("%s repaired: %s", self.segment, "nothing of it was whole: left an empty recording"
                           if readable is None else f"{readable // 1024} kB readable up to its last whole message")

    @property
    def file_stopped(self) -> bool:
        """The file could not be written on (a full disk): no picture is tried either."""
        return self.disk is None

    def _open_the_file(self) -> None:
        """The file and the viewer as the stream's sinks; on a full disk, one line and the
        viewer alone (the mesh goes on; `up` would restart a recorder that stopped into the
        same disk). A disk with no room is not tried: the SDK's failed first write is a
        traceback and a warning of its own."""
        why = f"disk full: {shutil.disk_usage(self.segment.parent).free // 1024} kB left" \
            if DiskGuard.full(self.segment) else None
        if why is None:
            try:
                self.rec.set_sinks(rr.FileSink(str(self.segment)), *self.viewer_sinks,
                                   default_blueprint=self.blueprint)
                return
            except RuntimeError as exc:  # its first write failed: the disk filled meanwhile
                why = _os_reason(exc)
                self.abandoned.append(self.rec)  # its file writer failed: never flushed or closed (_stop_the_file)
                if self.segment.exists() and self.segment.stat().st_size == 0:
                    self.segment.unlink()  # nothing of a recording in it
        self.log.error("cannot write the recording %s (%s): nothing is recorded to it; the mesh goes on",
                       self.segment, why)
        self.disk = None
        self.rec = self._fresh_stream()

    def _fresh_stream(self) -> rr.RecordingStream:
        """A stream without the file: to the viewer if one is connected (an abandoned
        stream's sinks cannot be changed), else to the null device. Not a disabled stream,
        which warns on every kind of call, nor one without sinks, which buffers in memory."""
        stream = rr.RecordingStream("wheelmesh", recording_id=self.run_id)
        stream.set_log_time_enabled(False)
        stream.set_sinks(*(self.viewer_sinks or [rr.FileSink(os.devnull)]), default_blueprint=self.blueprint)
        return stream

    def on_stop(self) -> None:
        self.handle_pending()
        for track in self.tracks:
            track.follower.finish()
        self._flush(final=True)
        self._describe()
        if self.file_stopped and not self.viewer_sinks:  # its line was said: nothing was finalised
            return
        try:
            self.rec.flush(timeout_sec=FINAL_FLUSH_S)
        except Exception as exc:  # noqa: BLE001  (the SDK raises its own: a viewer sink that never connected)
            self.log.warning("not everything reached the viewer: %s", exc)
        self.rec.disconnect()  # closes the file sink: writes the footer
        self.log.info("received per key: %s", dict(sorted(self.bus.counts()[0].items())))
        if self.bus.malformed:
            self.log.warning("malformed per key: %s", dict(self.bus.malformed))
        self.log.info("recording finalised: %s", self.segment)

    def _on_sample(self, sample: RawSample) -> None:
        if sample.key not in self.routes:
            self._route_estimate(sample.key)
        track, decoder, handler = self.routes.get(sample.key, (None, None, None))
        message = self.bus.decode(sample, decoder)  # counts every key, decodes ours
        if message is not None:
            handler(message)

    def _route_estimate(self, key: str) -> None:
        """A key `estimate/<name>/batch` of one of our robots, seen for the first time:
        an estimator of your own, recorded from now on."""
        for track in self.tracks:
            name = key.removeprefix(f"{track.keys.prefix}/estimate/").removesuffix("/batch")
            if key == track.keys.estimate_batch(name) and "/" not in name:
                self.routes[key] = (track, msgspec.msgpack.Decoder(OdometryBatch),
                                    lambda batch, track=track, name=name: track.on_estimate(name, batch))
                return
        self.routes[key] = (None, None, None)  # counted only

    def _on_marker(self, track: RobotTrack, m: Marker) -> None:
        for lap_number, error, distance in track.on_marker(m):
            self.log.info("%slap %d: odometry %.4f m from the truth, the robot %.4f m from its start",
                          f"{track.keys.robot}: " if len(self.tracks) > 1 else "", lap_number, error, distance)

    def _log_world(self) -> None:
        try:
            self.info = self.bus.request(self.keys.sim_info, None, SimInfo, timeout=0.5)
        except RequestError:
            return
        self.recording.control_hz = self.info.control_hz
        log_world(self.rec, self.info)
        for track in self.tracks:
            track.wheel_joints = log_true_robot(self.rec, self.info, track.scene)
            self.wheel_joints |= {track.scene.wheel(name): joint for name, joint in track.wheel_joints.items()}
        self._describe()

    def _describe(self) -> None:
        """The run in words, beside the views (a static document, replaced as it grows)."""
        info = self.info
        names = ", ".join(f"`{track.keys.robot}`" for track in self.tracks)
        lines = [f"# wheelmesh: robot{'s' if len(self.tracks) > 1 else ''} {names}", ""]
        if info is not None:
            lines.append(f"- world **{info.world}**, {info.pacing}, physics {info.physics_hz:g} Hz, "
                         f"state {info.control_hz:g} Hz; nominal wheel radius {info.nominal.radius:g} m, "
                         f"separation {info.nominal.separation:g} m")
        for track in self.tracks:
            who = f"**{track.keys.robot}**: " if len(self.tracks) > 1 else ""
            if track.mode:
                lines.append(f"- {who}controller **{track.mode}**")
            followed = track.follower
            if followed.last_tick is not None:
                lines.append(f"- {who}recorded up to sim time {followed.last_state_ns * 1e-9:.1f} s (tick "
                             f"{followed.last_tick}); {len([m for m in track.markers if parse_leg_label(m.label)])} "
                             "drive markers")
            laps = lap_figures(track.markers)
            if laps:
                lap, error, distance = laps[-1]
                lines.append(f"- {who}after lap {lap}: odometry {error * 1000:.1f} mm from the truth, the robot "
                             f"{distance * 1000:.1f} mm from its start")
            if track.last_error is not None:
                stamp, position, heading = track.last_error
                lines.append(f"- {who}odometry at {stamp * 1e-9:.1f} s: {position:.4f} m and "
                             f"{math.degrees(heading):.2f} deg from the truth")
        lines += ["", "Truth green (the robot from its URDF), odometry orange (the wireframe above it); "
                  "red: markers, labelled for the lap of the newest." if len(self.tracks) == 1 else
                  "Each robot its own colour: the truth (the robot from its URDF, the wide line), its odometry a "
                  "darker shade (the wireframe above it, the thin line); red: markers."]
        self.rec.log("description", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)

    # -- batches ---------------------------------------------------------------------------

    def _flush(self, *, final: bool = False) -> None:
        if self.info is None and not final:
            return  # the tick timeline needs the sim's rates: wait for sim/info
        for entity, columns in self.recording.pending.items():
            if not columns.stamps:
                continue
            stamps, values = columns.take()
            times = self.recording.times(stamps)
            if "scalars" in values:
                self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values["scalars"]))
            elif "series" in values:  # several series of one entity, a row of values per stamp
                self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values["series"]))
            elif "angle" in values:
                self._send_wheel(entity, times, values["angle"])
            else:
                self._send_poses(entity, times, values["x"], values["y"], values["theta"])
        for track in self.tracks:
            track.send(final=final)

    def _send_poses(self, entity: str, times: list, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> None:
        # The true base_link is on the wheel axle (the URDF's), the odometry's on the ground.
        height = np.full_like(x, self.info.nominal.radius if entity in self.truth_entities and self.info else 0.0)
        zeros = np.zeros_like(x)
        self.rec.send_columns(entity, indexes=times, columns=rr.Transform3D.columns(
            translation=np.column_stack([x, y, height]),
            quaternion=np.column_stack([zeros, zeros, np.sin(theta / 2), np.cos(theta / 2)])))

    def _send_wheel(self, entity: str, times: list, angles: np.ndarray) -> None:
        joint = self.wheel_joints[entity]
        # The frames were logged once (scene.log_true_robot): only the motion per row.
        moving = {rr.Transform3D.descriptor_translation().component, rr.Transform3D.descriptor_quaternion().component}
        columns = [c for c in joint.compute_transform_columns(angles.tolist(), clamp=False)
                   if c.component_descriptor().component in moving]
        self.rec.send_columns(entity, indexes=times, columns=columns)

    def write_png(self, path: Path) -> None:
        try:
            draw_trajectories(path, [RobotPaths(track.keys.robot, track.paths["true"].points,
                                                track.paths["estimated"].points,
                                                track.markers, track.scene.true_color, track.scene.estimated_color,
                                                track.estimates())
                                     for track in self.tracks],
                              self.info, run_id=self.run_id, mode=self.tracks[0].mode)
            self.log.info("picture written: %s", path)
        except OSError as exc:
            self.log.error("could not write %s: %s", path, exc)
