"""Scene recordings: what tiwm-record saves and tiwm-scenes --replay plays back.

File layout: the magic b"TIWMREC1", then records, each a little-endian uint32 length and a
msgpack Record. The first record is the header (kind "header"); every other one carries an
original wire payload (a Scene or a MapData) with its arrival time relative to the start, so a
recording replays byte for byte and is also valid calibration input.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Literal

import msgspec

MAGIC = b"TIWMREC1"
MAX_RECORD_BYTES = 64 << 20


class RecordingError(ValueError):
    pass


RecordKind = Literal["header", "scene", "map"]


class Record(msgspec.Struct, forbid_unknown_fields=True):
    kind: RecordKind
    t_ns: int  # arrival time since the recording began
    payload: bytes = b""
    vehicle: str = ""
    created_ns: int = 0


_enc = msgspec.msgpack.Encoder()
_dec = msgspec.msgpack.Decoder(Record)


class RecordingWriter:
    def __init__(self, path: str | Path, vehicle: str, created_ns: int):
        self._f = open(path, "wb")
        self._f.write(MAGIC)
        self.records = 0
        self._write(Record("header", 0, vehicle=vehicle, created_ns=created_ns))

    def _write(self, rec: Record) -> None:
        data = _enc.encode(rec)
        self._f.write(struct.pack("<I", len(data)) + data)
        self._f.flush()

    def add(self, kind: RecordKind, t_ns: int, payload: bytes) -> None:
        self._write(Record(kind, t_ns, payload))
        self.records += 1

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_recording(path: str | Path) -> tuple[Record, list[Record]]:
    """(header, records). A malformed file raises RecordingError naming the offset."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise RecordingError(f"cannot read recording {path}: {exc.strerror}") from None
    if not data.startswith(MAGIC):
        raise RecordingError(f"{path} is not a tiwm recording (bad magic; expected {MAGIC!r})")
    pos, records = len(MAGIC), []
    while pos < len(data):
        if pos + 4 > len(data):
            raise RecordingError(f"{path}: truncated record length at byte {pos}")
        (n,) = struct.unpack_from("<I", data, pos)
        if n > MAX_RECORD_BYTES or pos + 4 + n > len(data):
            raise RecordingError(f"{path}: truncated or oversized record at byte {pos}")
        try:
            records.append(_dec.decode(data[pos + 4 : pos + 4 + n]))
        except msgspec.MsgspecError as exc:
            raise RecordingError(f"{path}: malformed record at byte {pos}: {exc}") from None
        pos += 4 + n
    if not records or records[0].kind != "header":
        raise RecordingError(f"{path}: the first record is not a header")
    return records[0], records[1:]
