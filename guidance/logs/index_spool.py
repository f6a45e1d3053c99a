"""The MCAP writer's chunk indexes, kept in a temporary file instead of in memory.

An MCAP file's summary lists every chunk with the offset of its message index for every
channel in it: O(chunks x channels). The ``mcap`` writer keeps them all as Python objects
until ``finish()``. With a chunk per second (the recorder's crash bound) and ~1000 channels
(200 vehicles), that is about 40 kB a second: a 30-minute run grows the recorder by ~100 MB.
Here each chunk index is serialised as soon as it is made (the same bytes ``finish()`` would
write) to an anonymous temporary file, and streamed back into the summary at the end, so
the recorder's memory stays flat and the file keeps its full index (Foxglove needs the
message indexes to find a topic's messages).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import Writer

# mcap's Writer keeps its chunk indexes in this (name-mangled) list; tests check it exists
# in the installed version so that an mcap upgrade that renames it fails loudly.
WRITER_ATTRIBUTE = "_Writer__chunk_indices"


class _Serialised:
    """One already-serialised summary record; ``write`` is what mcap's ``finish()`` calls."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class SpooledChunkIndexes:
    """A list-like of chunk indexes on disk: ``append`` serialises, iteration reads back."""

    def __init__(self, block_bytes: int = 1 << 20) -> None:
        self._file = tempfile.TemporaryFile(prefix="swarm-guidance-mcap-index-")
        self._builder = RecordBuilder()
        self._count = 0
        self._block_bytes = block_bytes

    def append(self, index: ChunkIndex) -> None:
        index.write(self._builder)
        self._file.write(self._builder.end())
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[_Serialised]:
        self._file.flush()
        self._file.seek(0)
        while block := self._file.read(self._block_bytes):
            yield _Serialised(block)
        self._file.seek(0, 2)

    def close(self) -> None:
        self._file.close()


def spool_chunk_indexes(writer: Writer) -> SpooledChunkIndexes:
    """Make ``writer`` keep its chunk indexes on disk; call before the first message."""
    if not isinstance(getattr(writer, WRITER_ATTRIBUTE, None), list) or getattr(writer, WRITER_ATTRIBUTE):
        raise RuntimeError(f"this mcap version's Writer has no empty {WRITER_ATTRIBUTE} list to replace")
    spool = SpooledChunkIndexes()
    setattr(writer, WRITER_ATTRIBUTE, spool)
    return spool
