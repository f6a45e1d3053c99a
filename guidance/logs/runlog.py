"""Run logs: one MCAP file per run, written by ``simulate`` and ``record`` alike.

One channel per Zenoh key with the payload as on the wire, log and publish times, and the
scenario in the metadata; writers flush every ``flush_s`` and the reader tolerates a cut
tail. The layout is in docs/run-log.md.
"""

from __future__ import annotations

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


class RunLogError(ValueError):
    """A file that is not a readable run log; the message says why."""


def payload_type_for_key(prefix: str, key: str) -> type | None:
    """The wire payload type that a key under ``prefix`` carries, if it is one of ours."""
    if not key.startswith(prefix + "/"):
        return None
    first = key[len(prefix) + 1 :].split("/", 1)[0]
    return _SCHEMA_BY_CHUNK.get(first)


class RunLogWriter:
    """Append Zenoh samples to an MCAP run log.

    ``write(key, payload, log_time_s, ...)`` may be called from one thread at a time.
    """

    def __init__(self, path: str | Path, prefix: str, metadata: dict[str, str] | None = None,
                 flush_s: float = 1.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
        self._writer.start(profile=_PROFILE, library="swarm-guidance")
        meta = {"prefix": prefix, "format_version": "1"}
        meta.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, meta)
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[type, int] = {}
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self._closed = False
        self.count = 0

    def _channel(self, key: str, encoding: str) -> int:
        json_payload = encoding.startswith("application/json") or encoding == ""
        ch_key = (key, "json" if json_payload else encoding)
        cid = self._channels.get(ch_key)
        if cid is not None:
            return cid
        schema_id = 0
        kind = payload_type_for_key(self.prefix, key) if json_payload else None
        if kind is not None:
            schema_id = self._schemas.get(kind, 0)
            if not schema_id:
                schema = json.dumps(msgspec.json.schema(kind)).encode()
                schema_id = self._schemas[kind] = self._writer.register_schema(
                    name=f"swarm-guidance/{kind.KIND}/{kind.VERSION}", encoding="jsonschema", data=schema
                )
        cid = self._writer.register_channel(
            topic=key, message_encoding=ch_key[1], schema_id=schema_id, metadata={"zenoh_encoding": encoding}
        )
        self._channels[ch_key] = cid
        return cid

    def write(self, key: str, payload: bytes, log_time_s: float, publish_time_s: float | None = None,
              encoding: str = "application/json") -> None:
        """Append one sample; times in seconds (scenario or Unix time, see module doc)."""
        cid = self._channel(key, encoding)
        log_ns = int(round(log_time_s * 1e9))
        pub_ns = log_ns if publish_time_s is None else int(round(publish_time_s * 1e9))
        self._writer.add_message(channel_id=cid, log_time=max(log_ns, 0), publish_time=max(pub_ns, 0),
                                 data=bytes(payload), sequence=self.count & 0xFFFFFFFF)
        self.count += 1
        if self._flush_s and time.monotonic() - self._last_flush >= self._flush_s:
            self.flush()

    def write_payload(self, key: str, payload: msgspec.Struct, log_time_s: float) -> None:
        """Append one of our wire payloads, encoded as it would be on Zenoh."""
        self.write(key, wire.encode(payload), log_time_s, getattr(payload, "t", None),
                   wire.encoding_of(type(payload)))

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
                    samples.append(LogSample(ch.topic, record.data, record.log_time / 1e9, record.publish_time / 1e9,
                                             ch.metadata.get("zenoh_encoding", ch.message_encoding)))
                elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                    metadata.update(record.metadata)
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
