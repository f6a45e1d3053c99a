"""The chunk-index spool: the same file as mcap's own writer, with flat memory."""

import io
import tracemalloc

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from guidance.logs import index_spool
from guidance.logs.index_spool import spool_chunk_indexes


def _write(stream: io.BytesIO, spooled: bool, chunks: int, channels: int) -> None:
    w = Writer(stream, compression=CompressionType.ZSTD, chunk_size=512 * 1024)
    if spooled:
        spool_chunk_indexes(w)
    w.start(profile="test", library="test")
    schema = w.register_schema("s", "jsonschema", b"{}")
    ids = [w.register_channel(f"swarm/state/{i}", "json", schema) for i in range(channels)]
    t = 1_000
    for _ in range(chunks):
        for cid in ids:
            t += 1
            w.add_message(cid, t, b'{"x":1.0}', t)
        w.flush()
    w.finish()


def test_spooled_file_is_byte_for_byte_the_one_mcap_writes():
    plain, spooled = io.BytesIO(), io.BytesIO()
    _write(plain, False, chunks=40, channels=300)
    _write(spooled, True, chunks=40, channels=300)
    assert spooled.getvalue() == plain.getvalue()
    summary = make_reader(io.BytesIO(spooled.getvalue())).get_summary()
    assert len(summary.chunk_indexes) == 40
    assert all(len(c.message_index_offsets) == 300 for c in summary.chunk_indexes)
    topic = [m for _, _, m in make_reader(io.BytesIO(spooled.getvalue())).iter_messages(topics=["swarm/state/7"])]
    assert len(topic) == 40


def test_chunk_indexes_do_not_grow_the_writer_in_memory(tmp_path):
    def traced_growth(spooled: bool) -> int:
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            w = Writer(open(tmp_path / f"{spooled}.mcap", "wb"), compression=CompressionType.NONE)
            if spooled:
                spool_chunk_indexes(w)
            w.start()
            schema = w.register_schema("s", "jsonschema", b"{}")
            ids = [w.register_channel(f"k/{i}", "json", schema) for i in range(300)]
            for c in range(100):
                for cid in ids:
                    w.add_message(cid, c, b"{}", c)
                w.flush()
            return tracemalloc.get_traced_memory()[0] - base
        finally:
            tracemalloc.stop()

    in_memory, spooled = traced_growth(False), traced_growth(True)
    # 100 chunks x 300 channels of index: ~2 MB as Python dicts; the spool keeps none of it.
    assert in_memory > 1_500_000
    assert spooled < in_memory / 10


def test_an_mcap_writer_without_the_list_is_refused_loudly():
    w = Writer(io.BytesIO())
    setattr(w, index_spool.WRITER_ATTRIBUTE, None)
    try:
        spool_chunk_indexes(w)
    except RuntimeError as e:
        assert index_spool.WRITER_ATTRIBUTE in str(e)
    else:
        raise AssertionError("no error")
