"""wheelmesh streams in MCAP files (the `mcap` package): what `wheelmesh record` writes and
`wheelmesh replay` reads.

One channel per key (the topic is the key's suffix under `wheelmesh/<robot>/`, so a
recording replays under any robot's prefix; the robot is in the file's metadata), the
schema the message's msgspec Struct as JSON Schema (`jsonschema`), the messages JSON
(`json`). JSON, not the mesh's msgpack: Foxglove and the `mcap` CLI read JSON with a JSON
Schema as they are, and msgspec writes floats in the shortest form that reads back to
the same bits, so a replay is exact. Log and publish times are the sim time of the
message (a batch's newest row), the recording's timeline.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import msgspec
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from shared.contract.keys import Keys
from shared.contract.messages import (
    Clock,
    ControllerStatus,
    GroundTruth,
    JointStates,
    Marker,
    Message,
    Odometry,
    OdometryBatch,
    StateBatch,
    Transform,
    WheelCommand,
)

PROFILE = "wheelmesh"
MESSAGE_ENCODING, SCHEMA_ENCODING = "json", "jsonschema"


def recorded_streams(keys: Keys) -> dict[str, type[Message]]:
    """The keys `wheelmesh record` writes, with their message types."""
    return {
        keys.state: StateBatch, keys.odom_batch: OdometryBatch, keys.clock: Clock, keys.joint_states: JointStates,
        keys.ground_truth: GroundTruth, keys.odom: Odometry, keys.tf_odom_base_link: Transform,
        keys.cmd_wheels: WheelCommand, keys.controller_status: ControllerStatus, keys.marker_added: Marker,
    }


def stamp_of(message: Message) -> int:
    """The sim time a message belongs to (a batch: its newest row; unstamped: 0)."""
    stamp = getattr(message, "stamp_ns", 0)
    return max(stamp) if isinstance(stamp, list) and stamp else (stamp if isinstance(stamp, int) else 0)


class McapLog:
    """Writes messages of a robot's keys to an MCAP file, a channel per key."""

    def __init__(self, stream: BinaryIO, keys: Keys):
        self.keys = keys
        self.writer = Writer(stream, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="wheelmesh")
        self.writer.add_metadata("wheelmesh", {"robot": keys.robot, "time": "sim time, ns"})
        self.channels: dict[str, int] = {}
        self.encoder = msgspec.json.Encoder()
        self.messages = 0

    def _channel(self, key: str, message_type: type[Message]) -> int:
        channel = self.channels.get(key)
        if channel is None:
            schema = self.writer.register_schema(name=f"wheelmesh.{message_type.__name__}", encoding=SCHEMA_ENCODING,
                                                 data=json.dumps(msgspec.json.schema(message_type)).encode())
            topic = key.removeprefix(f"{self.keys.prefix}/")
            channel = self.channels[key] = self.writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema)
        return channel

    def write(self, key: str, message: Message) -> None:
        stamp = stamp_of(message)
        self.writer.add_message(channel_id=self._channel(key, type(message)), log_time=stamp, publish_time=stamp,
                                data=self.encoder.encode(message), sequence=self.messages)
        self.messages += 1

    def finish(self) -> None:
        self.writer.finish()


def read_log(path: Path, types: dict[str, type[Message]]) -> Iterator[tuple[str, int, Message]]:
    """(topic, log time, message) of every message on a topic of `types` (topic -> type),
    in log-time order."""
    decoders = {topic: msgspec.json.Decoder(message_type) for topic, message_type in types.items()}
    with path.open("rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            decoder = decoders.get(channel.topic)
            if decoder is not None:
                yield channel.topic, message.log_time, decoder.decode(message.data)


def topic_types() -> dict[str, type[Message]]:
    """Topic (a key's suffix) -> message type, for reading any robot's recording."""
    keys = Keys()
    return {key.removeprefix(f"{keys.prefix}/"): message_type for key, message_type in recorded_streams(keys).items()}
