"""Integrity of the log contract: CRCs checked on read, damage skipped (never a changed value or a
traceback), one chunk per episode, one writer per file, and recover.

The corpus: a small log cut at every offset (in steps), bytes flipped in every record of it, and files
that are not lfbl logs (a PNG, an empty file, text, an MCAP from another program).
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from lfbl_data import LogFormatError, LogSalvageWarning, read_log, recover
from lfbl_data.config import load_config
from lfbl_data.scan import MAGIC
from lfbl_data.schema import CHANNEL_IDS, EPISODE_TOPIC, STEP_TOPIC
from tests.helpers import run_cli


@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> Path:
    config = load_config(
        BicycleCollectConfig, overrides=["episodes=3", "steps=8", "exploration.input_noise=[0.1,0.1]"]
    )
    return Path(
        collect_bicycle(config, tmp_path_factory.mktemp("small") / "small.mcap", progress=False)["path"]
    )


def top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of every top-level record, by the MCAP framing."""
    out, pos = [], len(MAGIC)
    while pos < len(data) - len(MAGIC):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
    return out


def read_quietly(path: Path):
    """read_log, returning (log or None if refused, the warnings' text)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            log = read_log(path)
        except LogFormatError:
            return None, ""
    return log, " ".join(str(w.message) for w in caught)


def assert_values_unchanged(log, reference) -> None:
    """Every row read equals the reference's row for the same (episode, step)."""
    got = log.steps.drop("complete")
    want = reference.steps.drop("complete").join(got.select("episode", "step"), on=["episode", "step"])
    assert got.height == want.height
    assert got.sort("episode", "step").equals(want.sort("episode", "step"))


@pytest.mark.slow
def test_every_cut_keeps_whole_episodes_and_changes_nothing(small_log, tmp_path):
    reference = read_log(small_log)
    data = small_log.read_bytes()
    chunk_ends = [end for op, _, end in top_level_records(data) if op == 0x06]
    cut = tmp_path / "cut.mcap"
    offsets = sorted({*range(0, len(data), 37), *chunk_ends, *(e - 1 for e in chunk_ends)})
    for offset in offsets:
        cut.write_bytes(data[:offset])
        log, text = read_quietly(cut)
        if log is None:
            assert offset < chunk_ends[0], f"a cut at {offset}, after the first chunk, was refused"
            continue
        assert_values_unchanged(log, reference)
        whole = sum(end <= offset for end in chunk_ends)
        assert log.episodes.height == whole, offset  # one chunk per episode: no partial episode
        assert log.steps["complete"].all()
        if offset < len(data):
            assert "cut short" in text


@pytest.mark.slow
@pytest.mark.parametrize("where", ["opcode", "length", "start", "middle", "end"])
def test_a_flipped_byte_in_any_record_is_skipped_never_read(small_log, tmp_path, where):
    reference = read_log(small_log)
    data = small_log.read_bytes()
    bad = tmp_path / "bad.mcap"
    records = top_level_records(data)
    for number, (opcode, start, end) in enumerate(records):
        offset = {"opcode": start, "length": start + 1, "start": start + 9, "middle": (start + end) // 2}.get(
            where, end - 1
        )
        damaged = bytearray(data)
        damaged[offset] ^= 0x10
        bad.write_bytes(bytes(damaged))
        log, text = read_quietly(bad)
        if log is None:
            continue  # refused in one line (e.g. the format record itself was hit)
        assert_values_unchanged(log, reference)
        if opcode == 0x06 and where == "middle":  # a chunk's body: its episode is lost, and named
            episode = sum(op == 0x06 for op, _, _ in records[:number])
            assert episode not in log.episodes["episode"].to_list()
            assert f"episode(s) {episode} are lost" in text, text


def write_other_program_mcap(path: Path) -> Path:
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library="another program")
        schema = writer.register_schema("nav_msgs/msg/Odometry", "ros2msg", b"float64 x")
        channel = writer.register_channel("/odom", "cdr", schema)
        writer.add_message(channel, 0, b"\x00" * 8, 0)
        writer.finish()
    return path


FOREIGN = {
    "png": b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4,
    "empty": b"",
    "text": b"time,x,y\n0,1,2\n",
    "magic only": MAGIC,
}


@pytest.mark.parametrize("kind", [*FOREIGN, "other program"])
def test_files_that_are_not_lfbl_logs_are_refused_in_one_line(tmp_path, kind):
    path = tmp_path / f"{kind.replace(' ', '_')}.mcap"
    if kind == "other program":
        write_other_program_mcap(path)
    else:
        path.write_bytes(FOREIGN[kind])
    with pytest.raises(LogFormatError):
        read_log(path)
    result = run_cli("analysis.cli", str(path))
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def test_mcap_itself_reads_every_log_with_crcs_checked(small_log):
    with open(small_log, "rb") as f:
        seeking = list(SeekingReader(f, validate_crcs=True).iter_messages())
    with open(small_log, "rb") as f:
        streaming = list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert len(seeking) == len(streaming) > 0
    assert {channel.topic for _, channel, _ in seeking} >= {STEP_TOPIC, EPISODE_TOPIC}
    assert all(channel.id == CHANNEL_IDS[channel.topic] for _, channel, _ in seeking)


def test_each_chunk_holds_exactly_one_episode(small_log):
    with open(small_log, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    episodes = []
    for chunk in chunks:
        messages = [r for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
        ends = [m for m in messages if m.channel_id == CHANNEL_IDS[EPISODE_TOPIC]]
        steps = [m for m in messages if m.channel_id == CHANNEL_IDS[STEP_TOPIC]]
        assert len(ends) == 1 and len(steps) == 8
        episodes.append(ends[0].data)
    assert len(episodes) == 3


def test_a_second_writer_is_refused_and_the_first_log_is_whole(tmp_path):
    from lfbl_data import LogWriter

    out = tmp_path / "shared.mcap"
    first = LogWriter(out, {"lfbl.run": {"dt": "0.02"}})
    with pytest.raises(FileExistsError, match=r"shared\.mcap\.part exists: another command is writing"):
        LogWriter(out)
    result = run_cli("collectors.cli", "bicycle", "--out", str(out), "--episodes", "2", "--quiet")
    assert result.returncode == 2 and "another command is writing" in result.stderr
    first.close()
    assert out.is_file() and not out.with_name("shared.mcap.part").exists()
    result = run_cli("collectors.cli", "bicycle", "--out", str(out), "--episodes", "2", "--quiet")
    assert result.returncode == 2 and "already exists" in result.stderr and "--overwrite" in result.stderr
    assert read_log(out).episodes.height == 0  # untouched
    result = run_cli(
        "collectors.cli", "bicycle", "--out", str(out), "--episodes", "2", "--quiet", "--overwrite"
    )
    assert result.returncode == 0, result.stderr
    assert read_log(out).episodes.height == 2


def test_recover_keeps_what_passes_its_crc_and_refuses_what_it_should(small_log, tmp_path):
    data = bytearray(small_log.read_bytes())
    chunks = [(s, e) for op, s, e in top_level_records(bytes(data)) if op == 0x06]
    middle = (chunks[1][0] + chunks[1][1]) // 2
    data[middle] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data[: chunks[2][1] + 40]))  # damaged episode 1, then cut
    fixed = tmp_path / "fixed.mcap"
    report = recover(damaged, fixed)
    assert report.damage and not report.complete
    with pytest.warns(
        LogSalvageWarning, match=r"recovered from .*damaged\.mcap, where episode\(s\) 1 are lost"
    ):
        again = read_log(fixed)
    assert again.salvage.complete and not again.salvage.damage
    assert again.episodes["episode"].to_list() == [0, 2]
    assert_values_unchanged(again, read_log(small_log))
    with open(fixed, "rb") as f:
        summary = SeekingReader(f, validate_crcs=True).get_summary()
    topics = [c.topic for c in summary.channels.values()]
    assert len(topics) == len(set(topics)) and len(summary.schemas) == len(
        {s.name for s in summary.schemas.values()}
    )
    with pytest.raises(FileExistsError, match="already exists"):
        recover(damaged, fixed)
    png = tmp_path / "image.png"
    png.write_bytes(FOREIGN["png"])
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        recover(png, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists() and not (tmp_path / "out.mcap.part").exists()


def test_report_json_is_pure_json_with_warnings_on_stderr(small_log, tmp_path):
    import json

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small_log.read_bytes()[:-500])
    result = run_cli("analysis.cli", str(cut), "--json")
    assert result.returncode == 0, result.stderr
    assert np.isfinite(json.loads(result.stdout)[str(cut)]["steps"])
    assert "cut short" in result.stderr


def _damage(data: bytes, offset: int, value: int) -> bytes:
    damaged = bytearray(data)
    damaged[offset] = value
    return bytes(damaged)


def _read_and_recover(path: Path, tmp_path: Path, reference) -> tuple[str, object]:
    """(read_log's warning, the recovered log): every row kept unchanged, the recovered file read by
    mcap's SeekingReader (which trusts the indexes) with every message lfbl's own reader gets."""
    log, text = read_quietly(path)
    assert log is not None, "refused"
    assert_values_unchanged(log, reference)
    fixed = path.with_name(path.stem + "-fixed.mcap")
    recover(path, fixed, overwrite=True)
    again, _ = read_quietly(fixed)
    with open(fixed, "rb") as f:
        indexed = list(SeekingReader(f, validate_crcs=True).iter_messages())
    with open(fixed, "rb") as f:
        streamed = list(NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert len(indexed) == len(streamed) and again.steps.height == sum(
        c.topic == STEP_TOPIC for _, c, _ in indexed
    )
    assert_values_unchanged(again, reference)
    return text, again


def _message_indexes(data: bytes) -> list[tuple[int, int]]:
    return [(s, e) for op, s, e in top_level_records(data) if op == 0x07]


def test_a_wrong_message_index_is_named_with_what_an_indexed_reader_would_lose(small_log, tmp_path):
    """One byte of a message index set to 0x0B: lfbl still reads every step, but says what Foxglove,
    which trusts the index, loses, and names recover; recover's file has every message indexed."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    start, _ = _message_indexes(data)[0]  # the first chunk's /lfbl/step index
    bad = tmp_path / "index.mcap"
    bad.write_bytes(_damage(data, start + 9 + 6 + 8, 0x0B))  # the first entry's offset
    text, again = _read_and_recover(bad, tmp_path, reference)
    assert "message indexes of 1 chunk(s)" in text and "would lose or refuse 8 message(s)" in text
    assert "lfbl-collect recover" in text
    assert again.steps.height == reference.steps.height and not again.salvage.damage


def test_a_message_index_turned_into_a_message_is_dropped_not_read(small_log, tmp_path):
    """The opcode of a message index flipped to a message's: a bare message on /lfbl/step that lfbl
    never writes. Format 2 refused the whole log and recover copied the garbage."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    start, _ = _message_indexes(data)[0]
    bad = tmp_path / "opcode.mcap"
    bad.write_bytes(_damage(data, start, 0x05))
    text, again = _read_and_recover(bad, tmp_path, reference)
    assert "outside any chunk" in text and "message indexes of 1 chunk(s)" in text
    assert again.steps.height == reference.steps.height


def test_a_chunk_turned_into_metadata_loses_its_episode_and_adds_no_record(small_log, tmp_path):
    data, reference = small_log.read_bytes(), read_log(small_log)
    chunk = next(s for op, s, _ in top_level_records(data) if op == 0x06)
    bad = tmp_path / "meta.mcap"
    bad.write_bytes(_damage(data, chunk, 0x0C))
    log, text = read_quietly(bad)
    assert "" not in log.metadata and set(log.metadata) == set(reference.metadata)
    assert "no CRC key" in text and "episode(s) 0 are lost" in text
    _, again = _read_and_recover(bad, tmp_path, reference)
    assert "" not in again.metadata and again.episodes["episode"].to_list() == [1, 2]


@pytest.mark.parametrize("cut", [False, True])
def test_a_damaged_format_record_no_longer_makes_the_log_unreadable(small_log, tmp_path, cut):
    """The lfbl.format record's value damaged: a complete log reads it from its second copy, a .part
    (no second copy yet) from what its channels show; recover writes a log that reads cleanly."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    meta = [(s, e) for op, s, e in top_level_records(data) if op == 0x0C]
    start, end = meta[0]
    assert b"lfbl.format" in data[start:end]
    damaged = _damage(data, data.index(b"version", start) + 2, 0x21)  # its key garbled: the CRC fails
    if cut:
        damaged = damaged[: next(e for op, _, e in top_level_records(data) if op == 0x06) + 1]
    bad = tmp_path / "format.mcap"
    bad.write_bytes(damaged)
    text, again = _read_and_recover(bad, tmp_path, reference)
    assert "'lfbl.format' fails its CRC" in text
    if cut:
        assert "read as format 3" in text
    assert (
        again.metadata["lfbl.format"]["version"] == "3"
        and again.metadata["lfbl.run"] == reference.metadata["lfbl.run"]
    )


@pytest.mark.slow
def test_no_changed_byte_goes_unreported(small_log, tmp_path):
    """A changed byte anywhere in a log (every byte outside the chunks, metadata and schema records,
    every 97th inside them): the log is refused in one line or read with a warning, never silently; what is
    read is unchanged. The data section's CRC covers what no other check does: message indexes, the
    header, record framing."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    bad = tmp_path / "bad.mcap"
    silent = []
    bulky = [(s, e) for op, s, e in top_level_records(data) if op in (0x03, 0x06, 0x0C)]
    offsets = [o for o in range(len(data)) if o % 97 == 0 or not any(s + 9 < o < e for s, e in bulky)]
    for offset in offsets:
        bad.write_bytes(_damage(data, offset, data[offset] ^ 0x01))
        log, text = read_quietly(bad)
        if log is not None:
            assert_values_unchanged(log, reference)
            if not text:
                silent.append(offset)
    assert silent == []


@pytest.mark.parametrize(("which", "opcode"), [("header", 0x0E), ("header", 0x0B), ("metadata", 0x0A)])
def test_a_format_2_record_turned_into_a_summary_kind_is_reported(tmp_path, which, opcode):
    """Format 2 has no data CRC: a header or metadata record whose opcode became a summary kind was
    stepped over in silence (the damage campaign found them; @mcap/core refuses those files)."""
    from tests.helpers import FIXTURES

    old = FIXTURES / "bicycle_small_format2.mcap"
    data, reference = old.read_bytes(), read_log(old)
    start = next(s for op, s, _ in top_level_records(data) if op == {"header": 0x01, "metadata": 0x0C}[which])
    bad = tmp_path / "old.mcap"
    bad.write_bytes(_damage(data, start, opcode))
    log, text = read_quietly(bad)
    assert log is not None and text, "read in silence"
    assert_values_unchanged(log, reference)


@pytest.mark.parametrize("damage", ["footer opcode", "length over a chunk", "length past the end"])
def test_one_byte_in_the_middle_hides_no_later_episode(small_log, tmp_path, damage):
    """A message index turned into a footer (0x02), or its length broken, ended lfbl's scan there
    while Foxglove's reader reached every later chunk through the summary's chunk index (issue #40,
    item 7): lfbl now resumes at the next chunk that index names, and warns of damage, not a cut."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    start, end = _message_indexes(data)[0]  # after the first chunk: two episodes follow it
    later_chunk = next(s for op, s, _ in top_level_records(data) if op == 0x06 and s > end)
    bad = bytearray(data)
    if damage == "footer opcode":
        bad[start] = 0x02
    else:
        length = later_chunk + 40 - start - 9 if damage == "length over a chunk" else 1 << 40
        struct.pack_into("<Q", bad, start + 1, length)
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    text, again = _read_and_recover(tmp_path / "bad.mcap", tmp_path, reference)
    log, _ = read_quietly(tmp_path / "bad.mcap")
    assert log.steps.height == reference.steps.height == again.steps.height
    assert "cut short" not in text and "the summary's index" in text, text
    assert log.salvage.complete


def test_a_recovered_log_that_lost_a_chunk_of_raw_messages_says_so_when_read(tmp_path):
    """A recovered file that lost a raw topic's chunk read later without a warning (item 7)."""
    from tests.test_recorded import CSV_MAP, DRIVE, _import, drive, measurements, write_csv

    write_csv(tmp_path / "drive.csv", measurements(DRIVE, drive(DRIVE)))
    _import("csv", tmp_path / "drive.csv", CSV_MAP, tmp_path / "imported.mcap")
    data = bytearray((tmp_path / "imported.mcap").read_bytes())
    chunks = [(s, e) for op, s, e in top_level_records(bytes(data)) if op == 0x06]
    start, end = chunks[-1]  # the raw topic's messages come after the episodes
    data[(start + end) // 2] ^= 0xFF
    (tmp_path / "bad.mcap").write_bytes(bytes(data))
    recover(tmp_path / "bad.mcap", tmp_path / "fixed.mcap")
    log, text = read_quietly(tmp_path / "fixed.mcap")
    assert log.steps.height == read_log(tmp_path / "imported.mcap").steps.height
    assert "without 1 damaged chunk(s)" in text and "raw messages" in text, text


def test_a_garbled_key_in_the_second_copy_of_lfbl_format_does_not_hide_the_first(small_log, tmp_path):
    """A byte of the second lfbl.format record's crc32 key changed: the reader kept that copy (the
    last), which has no CRC key to check, then dropped it and refused the log, while recover trusted
    the first (issue #40, item 7). Both now keep the first intact copy."""
    data, reference = small_log.read_bytes(), read_log(small_log)
    copies = [
        (s, e) for op, s, e in top_level_records(data) if op == 0x0C and b"lfbl.format" in data[s : s + 40]
    ]
    assert len(copies) == 2
    start, end = copies[1]
    key = data.index(b"crc32", start, end)
    (tmp_path / "bad.mcap").write_bytes(_damage(data, key + 4, ord("3")))  # crc32 → crc33
    text, again = _read_and_recover(tmp_path / "bad.mcap", tmp_path, reference)
    assert (
        "lfbl-collect recover" in text and again.metadata["lfbl.format"] == reference.metadata["lfbl.format"]
    )


CUT_WHILE_READ = """
import os, sys
from pathlib import Path
from lfbl_data.records import checked_file_records
from lfbl_data.scan import ScanReport
path = Path(sys.argv[1])
report = ScanReport(file_size=path.stat().st_size)
records = checked_file_records(path, report)
for _ in range(20):
    next(records)
os.truncate(path, path.stat().st_size // 3)  # another program cuts the file under the reader
rest = sum(1 for _ in records)
print(rest, "|".join(report.damage))
"""


def test_a_log_cut_by_another_program_while_it_is_read_ends_the_scan_not_the_process(tmp_path):
    """The reader maps the file; touching a mapped page past a file's new end kills the process
    (SIGBUS). The scan checks the file's size as it goes and stops where it was cut, with a line."""
    import subprocess
    import sys

    config = load_config(BicycleCollectConfig, overrides=["episodes=64", "steps=200"])
    path = Path(collect_bicycle(config, tmp_path / "big.mcap", progress=False)["path"])
    size = path.stat().st_size
    result = subprocess.run(
        [sys.executable, "-c", CUT_WHILE_READ, str(path)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, (result.returncode, result.stderr[-500:])  # −7: killed by SIGBUS
    assert f"the file shrank from {size:,} to {size // 3:,} bytes while it was read" in result.stdout
