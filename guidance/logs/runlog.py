"""Run logs: one MCAP file per run, written by ``simulate`` and ``record`` alike.

One channel per Zenoh key with the payload as on the wire, log and publish times, and the
scenario in the metadata; writers flush every ``flush_s`` and the reader tolerates a cut
tail. The layout is in docs/run-log.md.
"""

from __future__ import annotations

import base64
import json
import logging
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import msgspec
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from guidance.contracts import wire
from guidance.logs.index_spool import spool_chunk_indexes

__all__ = ["RunLogWriter", "LogSample", "RunLog", "read_run_log", "RunLogError", "METADATA_NAME"]

log = logging.getLogger(__name__)

METADATA_NAME = "swarm-guidance"
_PROFILE = "swarm-guidance"
_SCHEMA_BY_CHUNK = {
    "state": wire.UavState,
    "setpoint": wire.Setpoint,
    "states": wire.StateBatch,
    "setpoints": wire.SetpointBatch,
    "inputs": wire.TickInputs,
    "target": wire.Target,
    "obstacle": wire.ObstacleState,
    "status": wire.VehicleStatus,
    "world": wire.WorldStatus,
    "metrics": wire.Metrics,
}


LIVELINESS = "zenoh/liveliness"
_UNIX_2001 = 978307200.0  # s: earlier stamps are a scenario clock, not Unix time
_LIVELINESS_SCHEMA_NAME = "swarm-guidance/liveliness/1"
_LIVELINESS_SCHEMA = {"type": "object", "title": "Liveliness",
                      "description": "A Zenoh liveliness token: appeared (alive) or went away.",
                      "properties": {"alive": {"type": "boolean"}}, "required": ["alive"]}
_WRAPPED_SCHEMA_NAME = "swarm-guidance/wrapped/1"
_WRAPPED_SCHEMA = {"type": "object", "title": "Wrapped", "description": "A non-JSON Zenoh payload, base64-encoded.",
                   "properties": {"encoding": {"type": "string"},
                                  "base64": {"type": "string", "contentEncoding": "base64"}},
                   "required": ["encoding", "base64"]}


class _AnyObject(msgspec.Struct, forbid_unknown_fields=False):
    """Any JSON object (every field skipped): msgspec checks the JSON without building it."""


_object_decoder = msgspec.json.Decoder(_AnyObject)
_WRAP_MARK = "__zenoh_wrapped__"


def _is_json_object(payload: bytes) -> bool:
    try:
        _object_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return False
    return True


def _wrap(encoding: str, payload: bytes, marked: bool = False) -> bytes:
    env = {"encoding": encoding, "base64": base64.b64encode(bytes(payload)).decode()}
    return json.dumps({_WRAP_MARK: True, **env} if marked else env).encode()


def _is_json(encoding: str) -> bool:
    return encoding == "" or encoding.startswith("application/json") or encoding.startswith("text/json")


class RunLogError(ValueError):
    """A file that is not a readable run log; the message says why."""


def payload_type_for_key(prefix: str, key: str) -> type | None:
    """The wire payload type that a key under ``prefix`` carries, if it is one of ours."""
    if not key.startswith(prefix + "/"):
        return None
    first = key[len(prefix) + 1 :].split("/", 1)[0]
    return _SCHEMA_BY_CHUNK.get(first)


class RunLogWriter:
    """Append Zenoh samples to an MCAP run log that Foxglove opens (docs/run-log.md).

    ``write(key, payload, log_time_s, ...)`` may be called from one thread at a time.
    One channel per key, JSON messages with a plain JSON Schema (wire.json_schema), liveliness
    tokens as JSON ``{"alive": bool}``, and, with ``scene`` (default on), the swarm in
    Foxglove's well-known schemas next to the raw channels (guidance/app/foxglove_scene.py).
    If the first sample's log time is before 2001, the log's times are a scenario clock
    (``simulate``): they are all written from ``time_base_s`` (default: the wall clock then,
    whole seconds), stored in the metadata, and taken off again by :func:`read_run_log`.
    """

    def __init__(self, path: str | Path, prefix: str, metadata: dict[str, str] | None = None,
                 flush_s: float = 1.0, scene: bool = True, time_base_s: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
        self._index_spool = spool_chunk_indexes(self._writer)  # flat memory over a long run
        self._writer.start(profile=_PROFILE, library="swarm-guidance")
        meta = {"prefix": prefix, "format_version": "2"}
        meta.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, meta)
        self._channels: dict[str, tuple[int, str]] = {}  # key -> (channel id, kind: json | liveliness | wrapped)
        self._schemas: dict[object, int] = {}
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self._closed = False
        self._base = time_base_s
        self._base_decided = False
        self._base_ns = 0
        self._scene = None
        if scene:
            from guidance.app.foxglove_scene import SceneTracker, origin_from_toml

            self._scene = SceneTracker(prefix, origin_from_toml(meta.get("scenario_toml", "")))
        self.count = 0
        
    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._schemas[name] = self._writer.register_schema(name=name, encoding=encoding, data=data)
        return sid

    def _channel(self, key: str, encoding: str) -> tuple[int, str]:
        got = self._channels.get(key)
        if got is not None:
            return got
        if encoding.startswith(LIVELINESS):
            kind, zenc = "liveliness", LIVELINESS
            sid = self._schema_id(_LIVELINESS_SCHEMA_NAME, "jsonschema", json.dumps(_LIVELINESS_SCHEMA).encode())
        elif _is_json(encoding):
            kind, zenc = "json", encoding
            payload_type = payload_type_for_key(self.prefix, key)
            if payload_type is not None:
                sid = self._schema_id(f"swarm-guidance/{payload_type.KIND}/{payload_type.VERSION}", "jsonschema",
                                      json.dumps(wire.json_schema(payload_type)).encode())
            else:
                sid = 0  # schemaless JSON: allowed by MCAP and Foxglove (message encoding json, schema 0)
        else:
            kind, zenc = "wrapped", ""
            sid = self._schema_id(_WRAPPED_SCHEMA_NAME, "jsonschema", json.dumps(_WRAPPED_SCHEMA).encode())
        cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid,
                                            metadata={"zenoh_encoding": zenc, "payload": kind})
        self._channels[key] = (cid, kind)
        return cid, kind

    def _ns(self, t: float) -> int:
        return max(int(round(t * 1e9)), 0) + self._base_ns

    def _decide_base(self, log_time_s: float) -> None:
        """On the first sample: a log time before 2001 is a scenario clock, and every stamp of
        the file is then written from a whole-second Unix base (integer ns, so the reader gets
        the same floats back); otherwise stamps are Unix times and written as they are."""
        self._base_decided = True
        if log_time_s < _UNIX_2001:
            base = int(time.time()) if self._base is None else int(self._base)
            self._writer.add_metadata(METADATA_NAME, {"time_base_s": str(base)})
            self._base_ns = base * 1_000_000_000

    def write(self, key: str, payload: bytes, log_time_s: float, publish_time_s: float | None = None,
              encoding: str = "application/json", decoded: msgspec.Struct | None = None) -> None:
        """Append one sample; times in seconds (Unix time, or a scenario clock, see the class doc)."""
        cid, kind = self._channel(key, encoding)
        if kind == "liveliness":
            data = b'{"alive":false}' if encoding.endswith(";delete") else b'{"alive":true}'
        elif kind == "wrapped":
            data = _wrap(encoding, payload)
        elif _is_json(encoding) and _is_json_object(payload):
            data = bytes(payload)
        else:  # not a JSON object, on a JSON channel: kept, in an envelope the reader opens
            data = _wrap(encoding, payload, marked=True)
        if not self._base_decided:
            self._decide_base(log_time_s)
        log_ns = self._ns(log_time_s)
        pub_ns = log_ns if publish_time_s is None else self._ns(publish_time_s)
        if self._scene is not None:
            # The messages' own stamps on the log's clock (a simulate log's base included), not the scenario's.
            for topic, msg in self._scene.observe(key, payload if decoded is None else decoded, log_ns / 1e9):
                self._write_foxglove(topic, msg, log_ns)
        self._writer.add_message(channel_id=cid, log_time=log_ns, publish_time=pub_ns,
                                 data=data, sequence=self.count & 0xFFFFFFFF)
        self.count += 1
        if self._flush_s and time.monotonic() - self._last_flush >= self._flush_s:
            self.flush()

    def _write_foxglove(self, topic: str, msg: object, log_ns: int) -> None:
        got = self._channels.get(topic)
        if got is None:
            schema = msg.get_schema()  # type: ignore[attr-defined]
            sid = self._schema_id(schema.name, schema.encoding, bytes(schema.data))
            cid = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid,
                                                metadata={"payload": "foxglove"})
            got = self._channels[topic] = (cid, "foxglove")
        self._writer.add_message(channel_id=got[0], log_time=log_ns, publish_time=log_ns,
                                 data=msg.encode(), sequence=self.count & 0xFFFFFFFF)  # type: ignore[attr-defined]

    def write_payload(self, key: str, payload: msgspec.Struct, log_time_s: float) -> None:
        """Append one of our wire payloads, encoded as it would be on Zenoh."""
        self.write(key, wire.encode(payload), log_time_s, getattr(payload, "t", None),
                   wire.encoding_of(type(payload)), decoded=payload)

    def flush(self) -> None:
        """Finish the chunk in progress and flush the file (a crash loses nothing before this)."""
        if not self._closed:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary section and close the file."""
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._index_spool.close()
            self._closed = True

    def __enter__(self) -> "RunLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class LogSample:
    """One logged Zenoh sample."""

    key: str
    payload: bytes
    log_time_s: float
    publish_time_s: float
    encoding: str


@dataclass
class RunLog:
    """A run log read into memory: samples in file order, metadata and any damage found."""

    path: Path
    samples: list[LogSample]
    metadata: dict[str, str]
    truncated: bool = False
    problems: list[str] = field(default_factory=list)

    @property
    def prefix(self) -> str:
        return self.metadata.get("prefix", "")


def read_run_log(path: str | Path) -> RunLog:
    """Read every complete sample of a run log; a truncated or damaged tail is reported, not raised.

    Raises RunLogError for a file that is not MCAP at all.
    """
    path = Path(path)
    samples: list[LogSample] = []
    metadata: dict[str, str] = {}
    problems: list[str] = []
    truncated = False
    channels: dict[int, Channel] = {}
    base_ns = 0
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise RunLogError(f"{path}: cannot open: {exc.strerror}") from None
    with f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise RunLogError(f"{path}: not an MCAP run log (bad magic bytes)")
        f.seek(0)
        try:
            for record in StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        problems.append(f"message on unknown channel {record.channel_id} skipped")
                        continue
                    kind = ch.metadata.get("payload", "json")
                    data, encoding = record.data, ch.metadata.get("zenoh_encoding", ch.message_encoding)
                    if kind == "foxglove":
                        continue  # derived for Foxglove, not a Zenoh sample
                    if kind == "liveliness":
                        alive = record.data.strip() != b'{"alive":false}'
                        data, encoding = b"", LIVELINESS + (";put" if alive else ";delete")
                    elif kind == "wrapped" or (kind == "json" and data.startswith(b'{"' + _WRAP_MARK.encode())):
                        try:
                            env = json.loads(record.data)
                            data, encoding = base64.b64decode(env["base64"]), str(env["encoding"])
                        except (ValueError, KeyError, TypeError) as exc:
                            problems.append(f"wrapped sample on {ch.topic} skipped: {exc}")
                            continue
                    samples.append(LogSample(ch.topic, data, (record.log_time - base_ns) / 1e9,
                                             (record.publish_time - base_ns) / 1e9, encoding))
                elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                    metadata.update(record.metadata)
                    if "time_base_s" in record.metadata:  # written before the first message it applies to
                        base_ns = int(float(record.metadata["time_base_s"])) * 1_000_000_000
                elif isinstance(record, Schema):
                    pass
        except (McapError, struct.error, zstandard.ZstdError, EOFError, ValueError) as exc:
            # A cut or corrupted stream surfaces as one of these (mcap's EndOfFile, a
            # short struct read, a broken zstd chunk); everything before it is kept.
            truncated = True
            problems.append(f"log ends early or is damaged after {len(samples)} samples ({type(exc).__name__}: {exc})")
    if truncated:
        log.warning("%s: %s", path, problems[-1])

    return RunLog(path=path, samples=samples, metadata=metadata, truncated=truncated, problems=problems)
