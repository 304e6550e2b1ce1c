"""`wheelmesh record --output FILE.mcap`: every stream of a robot into an MCAP file, in the
robotics format Foxglove and the `mcap` CLI open (the format: shared/contract/mcap_format.py);
with `--format rosbag2 --output DIR`, a ROS 2 bag of the ROS topics instead
(shared/contract/rosbag2_format.py: `ros2 bag play`, Foxglove and PlotJuggler read it;
written without ROS installed, and finished with its `metadata.yaml` on SIGINT/SIGTERM).

Zenoh callbacks only queue the raw sample; the node's thread decodes it (the bus counts
and skips what does not decode) and writes it. Never truncates: a restarted recorder
writes the next free `<stem>.<n>.mcap`. SIGINT/SIGTERM finish the file (its summary and
index); after a SIGKILL the chunks written so far still read sequentially. A full disk
stops the writing with one line and the recorder goes on (counting what arrives, so
that `up` does not restart it into the same full disk); what it wrote reads up to its
last whole chunk. Replay it with `wheelmesh replay`.

A recording is what arrived: ticks of the sim's state that never came (a link down, a
host cut off) are not fetched, but counted as missed (`record/stats`) and logged with
the sim times of the hole, so that no hole is silent.
"""

from __future__ import annotations

import argparse
import contextlib
import threading
from pathlib import Path

import msgspec

from shared.contract.keys import Keys
from shared.contract.mcap_format import McapLog, recorded_streams
from shared.contract.messages import StateBatch
from shared.mesh.bus import Bus, RawSample
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments, free_segment

DEFAULT_OUTPUT = {"mcap": Path("mission.mcap"), "rosbag2": Path("mission_rosbag2")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--format", choices=sorted(DEFAULT_OUTPUT), default="mcap",
                        help="mcap: wheelmesh's own streams (replayable); rosbag2: a ROS 2 bag of the ROS topics")
    parser.add_argument("--output", type=Path, default=None,
                        help="the file (mcap) or folder (rosbag2) to write, new; default mission.mcap or "
                             "mission_rosbag2")


def run(args: argparse.Namespace) -> int:
    # A restart: the next segment, never over what an earlier one wrote.
    path = free_segment(args.output or DEFAULT_OUTPUT[args.format])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if args.format == "rosbag2":
            # Here, not at the top: rosbags takes half a second to import, for MCAP too.
            from shared.contract.rosbag2_format import Rosbag2Log
            from shared.contract.rosbag2_format import recorded_keys as rosbag2_keys
            stream = None
            log_file, streams = Rosbag2Log(path, Keys(args.robot)), rosbag2_keys(Keys(args.robot))
        else:
            stream = path.open("xb")
            log_file, streams = McapLog(stream, Keys(args.robot)), recorded_streams(Keys(args.robot))
    except OSError as exc:
        raise ConfigError(f"cannot write {path}: {exc.strerror}") from exc
    except ValueError as exc:  # Keys: a bad --robot
        raise ConfigError(str(exc)) from exc
    try:
        with ServiceContext(args, "record") as ctx:
            StreamRecorder(ctx.bus, ctx.keys, ctx.stop, log_file, streams, path).run()
    finally:
        if stream is not None:
            with contextlib.suppress(OSError):  # what a full disk left in the buffer: said when the writing stopped
                stream.close()
    return 0


class StreamRecorder(Node):
    """Writes the samples of `streams` (key -> message type) with `log_file` (an McapLog or
    a Rosbag2Log: `write(key, message)`, `finish()`, `messages`)."""

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, log_file, streams: dict, path: Path):
        super().__init__("record", bus, keys, stop)
        self.path = path
        self.log_file = log_file  # None once the disk is full
        self.decoders = {key: msgspec.msgpack.Decoder(message_type) for key, message_type in streams.items()}
        self.state_key = keys.state
        self.last_state: tuple[int, int, int] | None = None  # (epoch, tick, stamp) of the newest state row come
        self.on(RawSample, self._on_sample)
        bus.subscribe_raw(keys.everything, self.inbox)
        self.serve_stats()
        self.log.info("recording %d streams of %s into %s", len(self.decoders), keys.prefix, path)

    def _on_sample(self, sample: RawSample) -> None:
        decoder = self.decoders.get(sample.key)
        message = self.bus.decode(sample, decoder)  # counts every key, decodes the recorded ones
        if isinstance(message, StateBatch) and sample.key == self.state_key:
            self._count_hole(message)
        if message is not None and self.log_file is not None:
            try:
                self.log_file.write(sample.key, message)
            except OSError as exc:
                self._stop_writing(exc)

    def _count_hole(self, batch: StateBatch) -> None:
        """Ticks between the newest state row come and this batch's first never came."""
        last = self.last_state
        if last is not None and last[0] == batch.epoch and batch.tick[0] > last[1] + 1:
            self.log.warning("the state of sim time %.3f to %.3f s never came (a link down?): not in the recording",
                             last[2] * 1e-9, batch.stamp_ns[0] * 1e-9)
            self.bus.count_missed("state ticks (not recorded)", batch.tick[0] - last[1] - 1)
        if last is None or last[0] != batch.epoch or batch.tick[-1] > last[1]:
            self.last_state = (batch.epoch, batch.tick[-1], batch.stamp_ns[-1])

    def _stop_writing(self, exc: OSError) -> None:
        self.log.error("cannot write %s (%s): recording stopped after %d messages; the file reads up to its last "
                       "whole chunk", self.path, exc.strerror, self.log_file.messages)
        self.log_file = None

    def on_stop(self) -> None:
        self.handle_pending()
        if self.log_file is None:
            return
        try:
            self.log_file.finish()
        except OSError as exc:
            self._stop_writing(exc)
            return
        self.log.info("recording finished: %d messages", self.log_file.messages)
