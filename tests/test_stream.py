"""Learning from a folder larger than memory, a file at a time (learners/streamed.py,
lfbl_data/folder.py): the same split and weights as in memory, bounded samples where they must be."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from learners import streamed
from learners.direct_model import DiskSteps, Steps
from learners.evaluate import model_of, split_episodes
from learners.lstsq import LstsqConfig, fit_lstsq
from learners.run_learner import run_direct, run_lstsq
from lfbl_data import LogSalvageWarning, read_log
from lfbl_data.folder import LogFiles
from tests.helpers import run_cli

TINY = 0.003
"""--memory [GB] under which the fleet folder (under 1 MB in all) streams"""


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """30 episodes as five files of at most 7 (a fleet's logs), written by the collector."""
    out = tmp_path_factory.mktemp("fleet") / "logs"
    done = run_cli(
        "collectors.cli", "bicycle", "--out", str(out), "--episodes", "30", "--file-episodes", "7",
        "--seed", "4", "--quiet",
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return out


def test_file_episodes_splits_a_collection_into_files_of_at_most_n(fleet):
    files = sorted(fleet.glob("*.mcap"))
    assert len(files) == 5
    counts = [read_log(f).episodes.height for f in files]
    assert sum(counts) == 30 and max(counts) <= 7


def test_a_pass_reads_every_step_as_the_folder_reads(fleet, tmp_path):
    whole = read_log(fleet)
    files = LogFiles.open(fleet, tmp_path)
    assert files.rows == whole.steps.height
    assert files.step_episodes == sorted(whole.steps["episode"].unique().to_list())
    assert pl.concat(files.frames()).equals(whole.steps)
    assert files.episodes.equals(whole.episodes)
    assert files.metadata == whole.metadata
    held = {3, 17}
    assert set(pl.concat(files.frames(held))["episode"].unique().to_list()) == held


def test_streamed_least_squares_fits_the_weights_of_the_whole_log(fleet, tmp_path, monkeypatch):
    monkeypatch.setattr(streamed, "HELDOUT_SHARE", 1.0)  # every held-out step kept: the scores compare
    log = read_log(fleet)
    train, _ = split_episodes(log, 0.2, 0)
    config = LstsqConfig(target="continuous")
    expected, stats = fit_lstsq(train, log.episodes, model_of(log), log.dt, config)
    evaluation = run_lstsq(config, fleet, tmp_path / "run", quiet=True, memory_gb=TINY)
    got = json.loads((tmp_path / "run" / "correction.json").read_text())
    np.testing.assert_allclose(got["offset"], expected.offset, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(got["gain"], expected.gain, rtol=1e-8, atol=1e-12)
    assert evaluation["fit"]["streamed_files"] == 5
    assert evaluation["fit"]["rows"] == stats["rows"]
    assert evaluation["fit"]["residual_rms"] == pytest.approx(stats["residual_rms"], rel=1e-9)
    in_memory = run_lstsq(config, fleet, tmp_path / "memory", quiet=True)
    assert "streamed_files" not in in_memory["fit"]
    assert evaluation["heldout_loss"] == pytest.approx(in_memory["heldout_loss"], rel=1e-9)
    assert evaluation["heldout_episodes"] == in_memory["heldout_episodes"]


def test_a_smaller_memory_setting_scores_a_seeded_sample_of_the_heldout_episodes(fleet, tmp_path):
    evaluation = run_lstsq(LstsqConfig(), fleet, tmp_path / "run", quiet=True, memory_gb=0.001)
    fit = evaluation["fit"]
    assert 1 <= fit["heldout_scored_episodes"] < fit["heldout_episodes_all"] == 6
    assert len(evaluation["heldout_episodes"]) == fit["heldout_scored_episodes"]


def test_a_damaged_file_among_many_is_skipped_by_name(fleet, tmp_path):
    folder = tmp_path / "logs"
    shutil.copytree(fleet, folder)
    (folder / "part-002.mcap").write_bytes(b"not an mcap file at all" * 100)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        files = LogFiles.open(folder, tmp_path / "spool")
    assert [f.name for f in files.files] == [
        "part-000.mcap",
        "part-001.mcap",
        "part-003.mcap",
        "part-004.mcap",
    ]
    assert any("skipped part-002.mcap" in str(w.message) for w in caught if w.category is LogSalvageWarning)
    done = run_cli(
        "learners.cli", "lstsq", "--log", str(folder), "--out", str(tmp_path / "run"), "--memory", str(TINY)
    )
    assert done.returncode == 0, done.stderr
    assert "skipped part-002.mcap" in done.stderr


def test_memory_outside_its_range_is_refused_in_one_line(fleet, tmp_path):
    done = run_cli(
        "learners.cli", "lstsq", "--log", str(fleet), "--out", str(tmp_path / "r"), "--memory", "0"
    )
    assert done.returncode != 0 and "--memory is in GB" in done.stderr and "Traceback" not in done.stderr


def test_an_epoch_of_a_large_log_is_the_next_slice_of_a_shuffled_pass():
    rows = 10
    steps = Steps(
        torch.arange(rows, dtype=torch.float64)[:, None], torch.zeros(rows, 2), torch.zeros(rows, 2), 1.0
    )
    generator = torch.Generator().manual_seed(0)
    seen = [steps.epoch(i, 4, generator, seed=3).phi[:, 0].tolist() for i in range(6)]
    assert [len(s) for s in seen] == [4, 4, 2, 4, 4, 2]
    for first in (0, 3):  # each pass (three epochs) takes every row once
        assert sorted(x for s in seen[first : first + 3] for x in s) == list(range(rows))
    assert seen[:3] != seen[3:]
    assert seen[1] == steps.epoch(1, 4, generator, seed=3).phi[:, 0].tolist()  # resumed: the same rows
    small = steps.epoch(0, 64, torch.Generator().manual_seed(0), seed=3)
    order = torch.randperm(rows, generator=torch.Generator().manual_seed(0))
    assert small.phi[:, 0].tolist() == order.double().tolist()  # a small log: a pass, as before


def test_disk_steps_read_back_seeded_blocks_of_what_was_written(tmp_path):
    rows, features = 5000, 3
    data = torch.arange(rows * (features + 4), dtype=torch.float64).reshape(rows, -1)
    store = DiskSteps(tmp_path / "rows.f64", features)
    for part in (data[:1234], data[1234:]):
        store.append(
            Steps(part[:, :features], part[:, features : features + 2], part[:, features + 2 :], 1.0)
        )
    store.done()
    assert store.rows == rows
    epoch = store.epoch(7, 2048, torch.Generator(), seed=1)
    again = store.epoch(7, 2048, torch.Generator(), seed=1)
    assert epoch.rows == 2048 and torch.equal(epoch.phi, again.phi)
    whole = torch.cat([epoch.phi, epoch.u, epoch.target], dim=1)
    first = (whole[:, 0] / (features + 4)).long()
    assert torch.equal(whole, data[first])  # every row read back whole, as written
    assert len(set(first.tolist())) == 2048
    assert store.sample(10**6, seed=0).rows == rows


@pytest.mark.slow
def test_direct_trains_a_file_at_a_time_and_scores_like_in_memory(fleet, tmp_path, monkeypatch):
    from learners.direct_model import DirectConfig

    monkeypatch.setattr(streamed, "HELDOUT_SHARE", 1.0)
    config = DirectConfig(max_epochs=30, polish_iterations=20)
    by_file = run_direct(config, fleet, tmp_path / "streamed", quiet=True, memory_gb=TINY)
    memory = run_direct(config, fleet, tmp_path / "memory", quiet=True)
    assert by_file["heldout_episodes"] == memory["heldout_episodes"]
    assert by_file["training"]["train_rows"] == memory["training"]["train_rows"]
    assert by_file["heldout_loss"]["nominal"] == pytest.approx(memory["heldout_loss"]["nominal"], rel=1e-12)
    for run in (by_file, memory):
        assert run["gap_closed_heldout_loss"] > 0.95
    assert not list(Path(tmp_path).glob("lfbl-rows-*"))


def test_sac_learns_from_a_seeded_sample_of_the_training_episodes(fleet, tmp_path, monkeypatch, capsys):
    from learners.run_learner import run_sac
    from learners.sac_config import SACConfig

    monkeypatch.setattr(streamed, "SAC_SHARE", 0.1)  # 0.1 × TINY holds 2,000 steps: 8 of 24 episodes
    monkeypatch.setattr(streamed, "HELDOUT_SHARE", 2.0)  # SAC keeps half: every held-out step
    config = SACConfig(steps=20, eval_every=20, checkpoint_every=20, hidden_units=(16,))
    evaluation = run_sac(config, fleet, tmp_path / "run", quiet=True, memory_gb=TINY)
    memory = run_sac(config, fleet, tmp_path / "memory", quiet=True)
    assert evaluation["heldout_episodes"] == memory["heldout_episodes"]  # the split of the whole log
    said = capsys.readouterr().err
    assert "learning from 8 of the 24 training episodes" in said
    assert np.isfinite(evaluation["heldout_loss"]["learned"])


@pytest.mark.slow
def test_a_streamed_direct_run_resumes_where_it_stopped(fleet, tmp_path):
    import dataclasses

    from learners.direct_model import DirectConfig

    config = DirectConfig(max_epochs=3, polish_iterations=0)
    first = run_direct(config, fleet, tmp_path / "run", quiet=True, memory_gb=TINY)
    assert first["training"]["epochs"] == 3
    longer = dataclasses.replace(config, max_epochs=5)
    resumed = run_direct(longer, None, tmp_path / "run", resume=True, quiet=True, memory_gb=TINY)
    assert resumed["training"]["epochs"] == 5
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["0", "1", "2", "3", "4", "5"]
