"""The log contract: round trip, salvage of cut files, SIGKILL, recover, cache, refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer
from numpy.testing import assert_array_equal
from polars.testing import assert_frame_equal

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.plants.bicycle import BicycleParams
from lfbl_data import LogFormatError, LogSalvageWarning, LogWriter, read_log, recover
from lfbl_data.config import load_config
from lfbl_data.schema import STEP_TOPIC, columns
from tests.helpers import FIXTURES, ROOT, run_batch, run_cli


def write(path: Path, batch, **kw) -> Path:
    with LogWriter(path, {"lfbl.run": {"dt": "0.02"}}, **kw) as writer:
        writer.write(batch)
    return path


def test_round_trip_keeps_every_value(tmp_path):
    batch = run_batch(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), n=3, steps=40)
    log = read_log(write(tmp_path / "a.mcap", batch))
    assert log.salvage.complete and log.steps.height == 120
    for group in ("x", "u", "u_cmd", "v", "y", "ydot"):
        assert_array_equal(
            log.steps.select(columns(group)).to_numpy(), getattr(batch, group).reshape(120, -1)
        )
    assert_array_equal(log.steps["clipped"].to_numpy(), batch.clipped.ravel())
    assert_array_equal(log.episodes["seed"].to_numpy(), batch.seed)
    assert_array_equal(log.episodes.select([f"final.{c}" for c in columns("x")]).to_numpy(), batch.final_x)
    assert log.steps["truncated"].sum() == 3 and not log.steps["terminated"].any()
    assert log.steps.filter(pl.col("truncated"))["step"].to_list() == [39, 39, 39]
    assert log.metadata["lfbl.run"] == {"dt": "0.02"}


def test_terminated_episodes_are_flagged_and_shorter(tmp_path):
    from collectors.collection.policies import RandomBallPolicy
    from collectors.collection.rollout import Episodes, SimulatedPlant, episode_seeds, rollout
    from collectors.control.controller import LinearizingController
    from collectors.plants.bicycle import Bounds, InitialStateBox, InputLimits

    p = BicycleParams()
    batch = rollout(
        SimulatedPlant(p, 0.02, InputLimits(), Bounds(position=5.5)),
        LinearizingController(p),
        RandomBallPolicy(),
        Episodes(episode_seeds(0, 0, 4), 100, InitialStateBox(p_x=(4.0, 5.5))),
    )
    log = read_log(write(tmp_path / "t.mcap", batch))
    ended = log.episodes.filter(pl.col("terminated"))
    assert ended.height >= 1
    assert (ended["steps"] < 100).all()
    assert log.steps["terminated"].sum() == ended.height


def chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, step messages) of every chunk, found with mcap's own parser."""
    out = []
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        channels = {}
        for record in reader.records:
            if isinstance(record, Chunk):
                inner = breakup_chunk(record)
                for r in inner:
                    if type(r).__name__ == "Channel":
                        channels[r.id] = r.topic
                steps = sum(isinstance(r, Message) and channels[r.channel_id] == STEP_TOPIC for r in inner)
                out.append((f.tell(), steps))
    return out


def test_file_cut_at_any_offset_keeps_every_complete_chunk(tmp_path):
    batch = run_batch(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), n=10, steps=60)
    full = write(tmp_path / "full.mcap", batch)
    whole = read_log(full).steps
    data = full.read_bytes()
    ends = chunk_ends(full)
    assert len(ends) == 10  # one chunk per episode
    offsets = sorted({*np.linspace(ends[0][0], len(data) - 1, 60).astype(int), *(e for e, _ in ends)})
    for offset in offsets:
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[:offset])
        with pytest.warns(LogSalvageWarning, match="bytes were not read"):
            log = read_log(cut)
        expected = sum(steps for end, steps in ends if end <= offset)
        assert log.steps.height == expected, offset
        assert_frame_equal(
            log.steps.drop("terminated", "truncated", "complete"),
            whole.head(expected).drop("terminated", "truncated", "complete"),
        )
        assert log.salvage.bytes_read <= offset


def test_a_part_that_grows_while_read_never_reports_negative_bytes(tmp_path, monkeypatch):
    """A collector still writing appends to the .part while it is read (after the reader took its
    size): the warning counts the bytes not read from the size after the read, never a negative."""
    import lfbl_data.records as records

    batch = run_batch(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), n=4, steps=60)
    data = write(tmp_path / "full.mcap", batch).read_bytes()
    (first, _), (second, _) = chunk_ends(tmp_path / "full.mcap")[:2]
    part = tmp_path / "log.mcap.part"
    part.write_bytes(data[:first])
    scan = records._scan_records

    def growing(path, report, steps):
        with open(path, "ab") as f:  # the next episode's chunk lands once the size was taken
            f.write(data[first:second])
        return scan(path, report, steps)

    monkeypatch.setattr(records, "_scan_records", growing)
    with pytest.warns(LogSalvageWarning) as caught:
        log = read_log(part)
    assert log.steps["episode"].n_unique() == 2 and log.salvage.bytes_read > first
    size = part.stat().st_size
    assert f"the last {size - log.salvage.bytes_read} of {size} bytes were not read" in str(caught[0].message)


@pytest.mark.slow
def test_killed_collector_leaves_every_finished_episode(tmp_path):
    out = tmp_path / "killed.mcap"
    part = out.with_name(out.name + ".part")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "collectors.cli",
            "bicycle",
            "--out",
            str(out),
            "--episodes",
            "100000",
            "--seed",
            "5",
            "--quiet",
            "--set",
            "batch=8",
        ],
        cwd=ROOT,
    )
    deadline = time.monotonic() + 900  # only a hang guard: the kill waits for the file, not the clock
    while (not part.exists() or part.stat().st_size < 600_000) and proc.poll() is None:
        assert time.monotonic() < deadline, "the collector wrote under 600 kB in 15 minutes"
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists() and part.exists()
    with pytest.warns(LogSalvageWarning):
        log = read_log(part)
    finished = log.episodes.height
    assert finished >= 5  # about 48 kB an episode: the kill came after ~12 episodes were on disk
    complete = log.steps.filter(pl.col("complete"))
    assert complete["episode"].n_unique() == finished
    # Every finished episode is exactly what an uninterrupted run with the same seed records.
    config = load_config(BicycleCollectConfig, overrides=[f"episodes={finished}", "seed=5", "batch=8"])
    reference = read_log(Path(collect_bicycle(config, tmp_path / "ref.mcap", progress=False)["path"]))
    assert_frame_equal(complete, reference.steps)
    assert_frame_equal(log.episodes, reference.episodes)

    fixed = tmp_path / "fixed.mcap"
    report = recover(part, fixed)
    assert not report.complete
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = read_log(fixed)
    said = [str(w.message) for w in caught]
    if report.dropped:  # the kill cut the last chunk mid-write (rarely): the file says it went without it
        assert len(said) == 1 and f"without {report.dropped} damaged chunk(s)" in said[0], said
    else:
        assert said == []
    assert again.salvage.complete
    assert_frame_equal(again.steps, log.steps)


def test_fixed_seed_gives_an_identical_log(tmp_path):
    config = load_config(BicycleCollectConfig, overrides=["episodes=3", "steps=30", "seed=11"])
    a = collect_bicycle(config, tmp_path / "a.mcap", progress=False)["path"]
    b = collect_bicycle(config, tmp_path / "b.mcap", progress=False)["path"]
    assert Path(a).read_bytes() == Path(b).read_bytes()


def write_foreign_log(path: Path) -> Path:
    """An MCAP file with lfbl's format metadata but a topic lfbl does not know."""
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        writer.add_metadata("lfbl.format", {"version": "1"})
        channel = writer.register_channel(
            "/odom", "json", writer.register_schema("acme.Odometry", "jsonschema", b"{}")
        )
        writer.add_message(channel, 0, b"{}", 0)
        writer.finish()
    return path


def test_unknown_topic_is_refused_with_its_name(tmp_path):
    with pytest.raises(LogFormatError, match=r"topic '/odom' with schema 'acme\.Odometry'"):
        read_log(write_foreign_log(tmp_path / "foreign.mcap"))


def test_non_mcap_file_is_refused(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("not a log")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        read_log(path)


def test_parquet_cache_is_used_and_rebuilt_when_the_log_changes(tmp_path, fixture_log):
    log_path = tmp_path / "log.mcap"
    log_path.write_bytes(fixture_log.read_bytes())
    cache = tmp_path / "cache"
    first = read_log(log_path, cache_dir=cache)
    assert (cache / "log.mcap.steps.parquet").is_file()
    assert_frame_equal(read_log(log_path, cache_dir=cache).steps, first.steps)
    batch = run_batch(BicycleParams(), BicycleParams(), n=1, steps=10)
    write(log_path, batch, overwrite=True)
    assert read_log(log_path, cache_dir=cache).steps.height == 10


def test_fixture_log_reads_back(fixture_log):
    log = read_log(fixture_log)
    assert log.steps.height == 600 and log.episodes.height == 6
    assert log.metadata["lfbl.run"]["seed"] == "7"
    assert "plant" in log.metadata["lfbl.run"] and "config" in log.metadata["lfbl.run"]


def test_cli_names_an_unknown_topic_in_one_line(tmp_path):
    path = write_foreign_log(tmp_path / "foreign.mcap")
    result = run_cli("analysis.cli", str(path))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lfbl-report: error: ") and "topic '/odom'" in lines[0]


def test_a_non_finite_batch_is_refused_and_the_episodes_before_it_are_kept(tmp_path):
    from lfbl_data.errors import LfblError

    good = run_batch(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), n=2, steps=20)
    bad = run_batch(BicycleParams(l_r=1.0), BicycleParams(l_r=0.5), n=2, steps=20, seed=1)
    bad.u[1, 7, 0] = np.nan
    path = tmp_path / "nan.mcap"
    with (
        pytest.raises(LfblError, match=r"u became NaN or inf at episode 3, step 7"),
        LogWriter(path) as writer,
    ):
        writer.write(good)
        writer.write(bad)
    assert not path.exists()
    kept = read_log(path.with_name("nan.mcap.part"))  # a whole MCAP file, marked incomplete
    assert kept.metadata["lfbl.end"]["complete"] == "false"
    assert kept.episodes["episode"].to_list() == [0, 1] and kept.steps.height == 40


def test_a_file_of_a_log_folder_that_does_not_read_is_skipped_by_name_not_the_folder_lost(tmp_path):
    """One bad file among a fleet's logs lost the whole run (issue #42, item 3)."""
    import shutil
    import warnings

    from lfbl_data import LogSalvageWarning, read_log

    one = read_log(FIXTURES / "bicycle_small.mcap")
    for name in ("a.mcap", "b.mcap"):
        shutil.copy(FIXTURES / "bicycle_small.mcap", tmp_path / name)
    (tmp_path / "c.mcap").write_bytes(b"not an mcap file at all")
    (tmp_path / "d.mcap").symlink_to(tmp_path / "gone.mcap")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        both = read_log(tmp_path)
    text = " ".join(str(w.message) for w in caught if issubclass(w.category, LogSalvageWarning))
    assert both.steps.height == 2 * one.steps.height
    assert "skipped c.mcap" in text and "skipped d.mcap" in text
