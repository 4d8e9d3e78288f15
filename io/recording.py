"""Scene recordings in MCAP, the log container ROS 2 records by default and Foxglove opens.

Channels, each with a schema: `/tiwm/scene` and `/tiwm/map` carry the original wire payloads,
byte for byte (message encoding msgpack, a JSON Schema of their fields generated from the
msgspec types), so that a recording replays and calibrates exactly; `/tiwm/plan` and
`/tiwm/status` the runtime's messages where asked for. A metadata record `tiwm` names the vehicle
and when the recording began. Log time is the arrival time, publish time the capture time.

Written and read with the `mcap` library (zstd-compressed chunks, indexed, with CRCs), a base
dependency, so the lightweight install records and replays; tiwm-view's own recordings come from
foxglove-sdk's writer and open in the same tools.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec

from tiwm.errors import TiwmError
from tiwm.io.scene.schema import MapData, Scene
from tiwm.io.zenoh.messages import PlanMessage, StatusMessage

FORMAT = "tiwm-recording/2"
RecordKind = Literal["scene", "map", "plan", "status"]
MCAP_MAGIC = b"\x89MCAP0\r\n"
TOPICS: dict[str, str] = {"scene": "/tiwm/scene", "map": "/tiwm/map", "plan": "/tiwm/plan", "status": "/tiwm/status"}
TYPES = {"scene": Scene, "map": MapData, "plan": PlanMessage, "status": StatusMessage}


class RecordingError(TiwmError, ValueError):
    pass


@dataclass(frozen=True)
class Header:
    vehicle: str
    created_ns: int  # wall time the recording began


@dataclass(frozen=True)
class Record:
    kind: RecordKind
    t_ns: int  # arrival time since the recording began
    payload: bytes


def schema_of(kind: str) -> tuple[str, bytes]:
    """The channel's schema: its name and a JSON Schema of the msgpack payload's fields."""
    cls = TYPES[kind]
    return f"tiwm.{cls.__name__}", json.dumps(msgspec.json.schema(cls), sort_keys=True).encode()


class RecordingWriter:
    """A tiwm recording; `json_topics` ({topic: (schema name, JSON Schema)}) adds JSON channels beside
    the tiwm ones (tiwm-sim's vehicle state), which readers of the recording pass over."""

    def __init__(
        self,
        path: str | Path,
        vehicle: str,
        created_ns: int,
        kinds: tuple[str, ...] = ("scene", "map"),
        json_topics: dict[str, tuple[str, dict]] | None = None,
    ):
        from mcap.writer import Writer

        try:
            self._file = open(path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file)
        self._writer.start(profile="", library=f"tiwm-edge {FORMAT}")
        self._writer.add_metadata("tiwm", {"format": FORMAT, "vehicle": vehicle, "created_ns": str(created_ns)})
        self.created_ns, self.records = created_ns, 0
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        for kind in kinds:
            name, data = schema_of(kind)
            schema_id = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
            self._channels[kind] = self._writer.register_channel(TOPICS[kind], "msgpack", schema_id)
            self._sequence[kind] = 0
        self._json: dict[str, int] = {}
        for topic, (name, schema) in (json_topics or {}).items():
            schema_id = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._json[topic] = self._writer.register_channel(topic, "json", schema_id)

    def add(self, kind: RecordKind, t_ns: int, payload: bytes, publish_ns: int | None = None) -> None:
        """One message, `t_ns` after the recording began; `publish_ns` (wall) defaults to the log time."""
        log_time = self.created_ns + t_ns
        self._sequence[kind] += 1
        self._writer.add_message(
            self._channels[kind], log_time, payload, publish_ns or log_time, sequence=self._sequence[kind]
        )
        self.records += 1

    def add_json(self, topic: str, t_ns: int, message: dict) -> None:
        """One message on a JSON channel, `t_ns` after the recording began."""
        log_time = self.created_ns + t_ns
        self._writer.add_message(self._json[topic], log_time, json.dumps(message).encode(), log_time)
        self.records += 1

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_recording(path: str | Path) -> tuple[Header, list[Record]]:
    """(header, records in log-time order). A truncated or foreign file raises RecordingError."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    path = Path(path)
    topics = {t: k for k, t in TOPICS.items()}
    channels: dict[int, str] = {}
    header, records, foreign = None, [], False
    try:
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                foreign = True
            else:
                f.seek(0)
                for rec in StreamReader(f, skip_magic=False, validate_crcs=True).records:
                    if isinstance(rec, Metadata) and rec.name == "tiwm":
                        header = Header(rec.metadata.get("vehicle", ""), int(rec.metadata.get("created_ns", "0")))
                    elif isinstance(rec, Channel) and rec.topic in topics:
                        channels[rec.id] = topics[rec.topic]
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        records.append((rec.log_time, channels[rec.channel_id], rec.data))
    except OSError as exc:
        raise RecordingError(f"cannot read recording {path}: {exc.strerror or exc}") from None
    except (EndOfFile, struct.error):  # a valid start, then the file ends inside a record
        raise RecordingError(f"{path}: truncated (the file ends inside a record)") from None
    except (McapError, ValueError) as exc:
        raise RecordingError(f"{path} is a damaged MCAP file ({exc or type(exc).__name__})") from None
    if foreign:
        raise RecordingError(f"{path} is not a tiwm recording (not an MCAP file)")
    if header is None:
        raise RecordingError(f"{path} is not a tiwm recording (no 'tiwm' metadata record)")
    records.sort(key=lambda r: r[0])
    return header, [Record(kind, t - header.created_ns, data) for t, kind, data in records]  # type: ignore[arg-type]


class JsonLog:
    """An MCAP file of JSON channels (what Foxglove plots): one schema per topic, messages as dicts."""

    def __init__(self, path: str | Path, schemas: dict[str, tuple[str, dict]], metadata: dict[str, str] | None = None):
        from mcap.writer import Writer

        try:
            self._file = open(path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from None
        self._writer = Writer(self._file)
        self._writer.start(library=f"tiwm-edge {FORMAT}")
        if metadata:
            self._writer.add_metadata("tiwm", metadata)
        self._channels = {
            topic: self._writer.register_channel(
                topic, "json", self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            )
            for topic, (name, schema) in schemas.items()
        }
        self.messages = 0

    def log(self, topic: str, t_ns: int, message: dict) -> None:
        self._writer.add_message(self._channels[topic], t_ns, json.dumps(message).encode(), t_ns)
        self.messages += 1

    def close(self) -> None:
        self._writer.finish()
        self._file.close()
