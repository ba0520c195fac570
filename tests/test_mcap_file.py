"""lfbl's chunk writer (lfbl_data/mcap_file.py): what it writes on its writer thread is what mcap
reads back, CRCs checked, and a failed write is raised, never lost, with nothing written after it."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader

from lfbl_data.mcap_file import IN_FLIGHT, ChunkWriter


def write_chunks(stream, chunks: int, per_chunk: int = 50) -> list[tuple[int, int, bytes]]:
    """Write ``chunks`` chunks on two channels; return (channel, log time, payload) as written."""
    writer = ChunkWriter(stream, profile="test", library="test")
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = [writer.register_channel(f"/t{i}", "json", schema) for i in range(2)]
    writer.add_metadata("m", {"k": "v"})
    written = []
    for c in range(chunks):
        times = c * 1000 + np.arange(per_chunk)
        ids = np.array([channels[t % 2] for t in range(per_chunk)])
        payloads = [f'{{"chunk":{c},"i":{i}}}'.encode() for i in range(per_chunk)]
        writer.add_chunk(ids, times, payloads)
        written += list(zip(ids.tolist(), times.tolist(), payloads, strict=True))
    writer.finish()
    return written


def test_mcap_reads_back_every_message_with_crcs_checked():
    stream = io.BytesIO()
    written = write_chunks(stream, chunks=3 * IN_FLIGHT)
    stream.seek(0)
    seeking = [
        (c.id, m.log_time, m.data) for _, c, m in SeekingReader(stream, validate_crcs=True).iter_messages()
    ]
    stream.seek(0)
    streamed = NonSeekingReader(stream, validate_crcs=True)
    assert [(c.id, m.log_time, m.data) for _, c, m in streamed.iter_messages()] == written
    assert seeking == written
    stream.seek(0)
    summary = SeekingReader(stream).get_summary()
    assert len(summary.chunk_indexes) == 3 * IN_FLIGHT
    assert summary.statistics.message_count == len(written)


class FailingStream(io.BytesIO):
    """A stream whose ``fail_at``-th write raises (a full disk), recording every write it was given."""

    def __init__(self, fail_at: int) -> None:
        super().__init__()
        self.fail_at, self.writes = fail_at, 0

    def write(self, data) -> int:
        self.writes += 1
        if self.writes == self.fail_at:
            raise OSError(28, "No space left on device")
        if self.writes > self.fail_at:
            raise AssertionError("written to after a failed write")
        return super().write(data)


@pytest.mark.parametrize("fail_at", [3, 6, 20])
def test_a_failed_write_on_the_writer_thread_is_raised_and_nothing_follows_it(fail_at):
    stream = FailingStream(fail_at)
    with pytest.raises(OSError, match="No space left"):
        write_chunks(stream, chunks=10)
    assert stream.writes == fail_at  # the failed write was the last one tried
