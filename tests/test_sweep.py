"""Sweeps (learners/sweep.py): local and Ray engines agree, failures are recorded, resume skips work;
and collection fan-out (collectors/collection/fanout.py) with a folder of logs read as one."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis.sweep_report import build_sweep_report
from learners.sweep import load_sweep, settings_of
from learners.sweep_engines import run_sweep
from lfbl_data import LogFormatError, read_log
from lfbl_data.config import ConfigError
from tests.helpers import run_cli

pytestmark = pytest.mark.slow  # make test-fast skips this module

SAC_SWEEP = """
learner = "sac"
log = "{log}"
seeds = [0, 1]
[base]
steps = 60
eval_every = 30
checkpoint_every = 60
batch_size = 32
[grid]
critic_learning_rate = [1e-4, 3e-4]
initial_temperature = [0.1, 0.5]
"""

LSTSQ_SWEEP = """
learner = "lstsq"
log = "{log}"
seeds = [0, 1]
[grid]
holdout = [0.2, 0.3]
"""

FAILING_SWEEP = """
learner = "sac"
log = "{log}"
seeds = [0, 1]
[base]
steps = 20
eval_every = 10
batch_size = 16
[grid]
"problem.framing" = ["residual", "structured"]   # offline SAC refuses the structured framing when it runs
"""


def _write(folder: Path, text: str, log: Path) -> Path:
    path = folder / "sweep.toml"
    path.write_text(text.format(log=log))
    return path


def _results(trials: pl.DataFrame) -> pl.DataFrame:
    return trials.drop("wall_seconds")


@pytest.mark.xdist_group("ray")  # one Ray at a time (see tests/test_cluster.py)
def test_asha_stops_trials_on_ray_and_records_them(tmp_path, fixture_log):
    import ray

    text = SAC_SWEEP.replace("seeds = [0, 1]", 'seeds = [0, 1]\nscheduler = "asha"').replace(
        "eval_every = 30", "eval_every = 10"
    )
    sweep = _write(tmp_path, text, fixture_log)
    with pytest.raises(ConfigError, match="--engine ray"):  # ASHA is Tune's: the local engine refuses it
        run_sweep(sweep, tmp_path / "local", engine="local", workers=2, progress=False)
    assert not (tmp_path / "local").exists()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        trials = run_sweep(sweep, tmp_path / "ray", engine="ray", workers=2, progress=False)
    finally:
        ray.shutdown()
    assert set(trials["status"]) <= {"ok", "stopped"}, trials
    stopped = trials.filter(pl.col("status") == "stopped")
    assert all(r.startswith("stopped early by ASHA at step ") for r in stopped["reason"])
    finished = trials.filter(pl.col("status") == "ok")
    assert finished.height >= 1 and finished["heldout_loss"].is_finite().all()  # the first at every rung
    summary = pl.read_csv(tmp_path / "ray" / "summary.csv")
    assert summary["stopped"].sum() == stopped.height and summary["failed"].sum() == 0


def test_asha_is_refused_for_least_squares(tmp_path, fixture_log):
    sweep = _write(
        tmp_path, LSTSQ_SWEEP.replace("seeds = [0, 1]", 'seeds = [0, 1]\nscheduler = "asha"'), fixture_log
    )
    with pytest.raises(ConfigError, match="only sac"):
        load_sweep(sweep)


def test_a_raising_trial_is_recorded_and_the_sweep_goes_on(tmp_path, fixture_log):
    sweep = _write(tmp_path, FAILING_SWEEP, fixture_log)
    trials = run_sweep(sweep, tmp_path / "out", workers=2, progress=False)
    failed = trials.filter(pl.col("status") == "failed")
    assert failed["setting"].to_list() == ["problem.framing=structured"] * 2
    assert all("LfblError: offline SAC learns the residual framing only" in r for r in failed["reason"])
    ok = trials.filter(pl.col("status") == "ok")
    assert ok.height == 2 and ok["heldout_loss"].is_finite().all()
    summary = pl.read_csv(tmp_path / "out" / "summary.csv")
    assert summary["failed"].to_list() == [0, 2]
    report, table = build_sweep_report(tmp_path / "out")
    assert (report.parent / "robustness.png").stat().st_size > 10_000
    assert "problem.framing=structured | 2 | 2 |" in table and "residual framing only" in report.read_text()


def test_resume_skips_finished_trials_and_refuses_another_sweep(tmp_path, fixture_log):
    sweep = _write(tmp_path, FAILING_SWEEP, fixture_log)
    out = tmp_path / "out"
    run_sweep(sweep, out, workers=2, progress=False)
    records = {p.parent.name: p for p in (out / "trials").glob("*/trial.json")}
    assert len(records) == 4
    stamps = {name: p.stat().st_mtime_ns for name, p in records.items()}
    records["s000-seed1"].unlink()  # as if the sweep was killed during this trial
    result = run_cli("learners.cli", "sweep", "--config", str(sweep), "--out", str(out), "--quiet")
    assert result.returncode == 2 and "2 of 4 trials failed" in result.stderr, result.stderr  # not success
    assert "--retry-failed" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "3 finished, running 1" in result.stdout
    for name, stamp in stamps.items():
        if name != "s000-seed1":
            assert records[name].stat().st_mtime_ns == stamp, f"{name} was run again"
    assert json.loads(records["s000-seed1"].read_text())["status"] == "ok"
    retried = run_sweep(sweep, out, workers=1, retry_failed=True, progress=False)
    assert retried.filter(pl.col("status") == "failed").height == 2  # re-run, and failed again
    assert records["s000-seed0"].stat().st_mtime_ns == stamps["s000-seed0"]

    other = tmp_path / "other.toml"
    other.write_text(sweep.read_text().replace("seeds = [0, 1]", "seeds = [0, 1, 2]"))
    result = run_cli("learners.cli", "sweep", "--config", str(other), "--out", str(out))
    assert result.returncode == 2 and "holds a different sweep" in result.stderr


def test_sweep_files_are_checked_before_anything_runs(tmp_path, fixture_log):
    bad_key = _write(tmp_path, LSTSQ_SWEEP.replace("holdout = [", "hold_out = ["), fixture_log)
    with pytest.raises(ConfigError, match="hold_out"):
        run_sweep(bad_key, tmp_path / "a", progress=False)
    assert not (tmp_path / "a" / "trials").exists()
    (tmp_path / "b.toml").write_text('learner = "sac"\nlog = "x.mcap"\nsearch = "random"\n')
    with pytest.raises(ConfigError, match=r"\[random\] table"):
        load_sweep(tmp_path / "b.toml")


def test_random_search_draws_are_seeded_and_in_range(tmp_path):
    (tmp_path / "r.toml").write_text(
        'learner = "sac"\nlog = "x.mcap"\nsearch = "random"\nsamples = 20\n'
        "[random]\nactor_learning_rate = { log_uniform = [1e-5, 1e-3] }\n"
        "hidden_units = { choice = [[64, 64], [256, 256]] }\nsteps = { integer = [10, 20] }\n"
    )
    a, b = settings_of(load_sweep(tmp_path / "r.toml")), settings_of(load_sweep(tmp_path / "r.toml"))
    assert a == b and len(a) == 20
    assert all(1e-5 <= s["actor_learning_rate"] <= 1e-3 and 10 <= s["steps"] <= 20 for s in a)
    assert {tuple(s["hidden_units"]) for s in a} == {(64, 64), (256, 256)}


@pytest.mark.xdist_group("ray")  # one Ray at a time (see tests/test_cluster.py)
def test_fanned_out_collection_reads_as_the_single_file_run(tmp_path):
    common = ("bicycle", "--episodes", "9", "--seed", "4", "--quiet")
    single = run_cli("collectors.cli", *common, "--out", str(tmp_path / "one.mcap"))
    fanned = run_cli("collectors.cli", *common, "--out", str(tmp_path / "fan"), "--workers", "2")
    on_ray = run_cli(
        "collectors.cli", *common, "--out", str(tmp_path / "ray"), "--workers", "2", "--engine", "ray"
    )
    assert single.returncode == 0 and fanned.returncode == 0, fanned.stderr
    assert on_ray.returncode == 0, on_ray.stderr
    # --engine ray writes the same files as the local worker processes
    assert_frame_equal(read_log(tmp_path / "fan").steps, read_log(tmp_path / "ray").steps)
    assert sorted(p.name for p in (tmp_path / "fan").glob("*.mcap")) == ["part-000.mcap", "part-001.mcap"]
    one, folder = read_log(tmp_path / "one.mcap"), read_log(tmp_path / "fan")
    assert_frame_equal(one.steps, folder.steps)
    assert_frame_equal(one.episodes, folder.episodes.drop("source"))
    assert folder.episodes["source"].unique().sort().to_list() == ["part-000.mcap", "part-001.mcap"]


def test_a_folder_mixing_plants_is_refused_and_vary_keeps_them_apart(tmp_path):
    result = run_cli(
        "collectors.cli",
        "bicycle",
        "--episodes",
        "2",
        "--quiet",
        "--out",
        str(tmp_path / "v"),
        "--vary",
        "plant.l_r=[0.8,1.2]",
    )
    assert result.returncode == 0, result.stderr
    folders = sorted(p.name for p in (tmp_path / "v").iterdir())
    assert folders == ["plant.l_r=0.8", "plant.l_r=1.2"]
    for name, l_r in zip(folders, (0.8, 1.2), strict=True):
        assert json.loads(read_log(tmp_path / "v" / name).metadata["lfbl.run"]["plant"])["l_r"] == l_r
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name in folders:
        (mixed / f"{name}.mcap").write_bytes((tmp_path / "v" / name / "part-000.mcap").read_bytes())
    with pytest.raises(LogFormatError, match="plant"):
        read_log(mixed)
    # Two runs whose episode numbers clash are renumbered, not merged.
    twice = tmp_path / "twice"
    twice.mkdir()
    for i in range(2):
        (twice / f"{i}.mcap").write_bytes((tmp_path / "v" / folders[0] / "part-000.mcap").read_bytes())
    assert read_log(twice).episodes["episode"].to_list() == [0, 1, 2, 3]


MOUNTS = """\
/dev/sda1 / ext4 rw,relatime 0 0
nas:/export /mnt/shared nfs4 rw,relatime 0 0
s3fs /mnt/bucket fuse.s3fs rw 0 0
tmpfs /mnt/shared/scratch tmpfs rw 0 0
/dev/sdb1 /mnt/my\\040disk xfs rw 0 0
"""


def test_a_sweep_folder_the_cluster_cannot_see_is_refused():
    from collectors.collection.cluster import filesystem_of, storage_problem

    assert filesystem_of(Path("/home/me/runs"), MOUNTS) == "ext4"
    assert filesystem_of(Path("/mnt/shared/runs"), MOUNTS) == "nfs4"
    assert filesystem_of(Path("/mnt/shared/scratch/x"), MOUNTS) == "tmpfs"  # the longest mount point
    assert filesystem_of(Path("/mnt/my disk/x"), MOUNTS) == "xfs"  # /proc/mounts escapes spaces
    assert filesystem_of(Path("/mnt/sharedfoo"), MOUNTS) == "ext4"  # a prefix of a name is not a parent
    problem = storage_problem(Path("/home/me/runs"), 3, "ext4")
    assert "3 machines" in problem and "--out" in problem
    assert storage_problem(Path("/home/me/runs"), 1, "ext4") == ""  # one machine shares with itself
    assert storage_problem(Path("/mnt/shared/runs"), 3, "nfs4") == ""
    assert storage_problem(Path("/mnt/bucket/runs"), 3, "fuse.s3fs") == ""


def test_a_ray_address_nothing_answers_at_is_named_at_once():
    import socket

    from collectors.collection.cluster import unreachable

    with socket.socket() as free:  # a port nothing listens on: bind it, then let it go
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    assert "refused" in unreachable(f"127.0.0.1:{port}").lower()
    assert "refused" in unreachable(f"ray://127.0.0.1:{port}").lower()
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        assert unreachable(f"127.0.0.1:{server.getsockname()[1]}") == ""
    assert unreachable("auto") == "" and unreachable("local") == ""  # Ray's own names: left to Ray
