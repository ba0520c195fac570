"""The Ray engines on a real multi-node cluster: two Ray nodes (a head and a worker, each its own
raylet with one CPU) started on this machine by ``ray.cluster_utils.Cluster``, joined through
``RAY_ADDRESS`` as a user joins theirs. A sweep and a collection split across the nodes equal the
local engine's; a node killed mid-sweep loses no finished trial, and ``--retry-failed`` completes the
sweep with the same numbers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
from polars.testing import assert_frame_equal

from lfbl_data import read_log
from tests.helpers import ROOT, run_cli

# One Ray at a time: `make test` runs on two xdist workers, and the Ray tests share one (--dist loadgroup).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("ray")]

SWEEP = """
learner = "sac"
log = "{log}"
seeds = [0, 1]
[base]
steps = 150
eval_every = 50
checkpoint_every = 150
batch_size = 32
select = "best-step"   # each seed's own policy, even where the nominal validates better
[grid]
critic_learning_rate = [1e-4, 3e-4]
"""


@pytest.fixture(scope="module")
def cluster():
    """Two Ray nodes on this machine (one CPU each); RAY_ADDRESS names the head, as on a real
    cluster, for every command the tests start."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    worker = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    os.environ["RAY_ADDRESS"] = cluster.address
    try:
        yield cluster, worker
    finally:
        os.environ.pop("RAY_ADDRESS", None)
        cluster.shutdown()


def _sweep(args: list[str], timeout: float = 1200) -> subprocess.CompletedProcess:
    """A sweep run to its end (the timeout only stops a hung one: a busy machine is slow, not wrong)."""
    return run_cli("learners.cli", "sweep", "--quiet", *args, timeout=timeout)


def _records(out: Path) -> pl.DataFrame:
    return pl.read_csv(out / "trials.csv").drop("wall_seconds").sort("id")


def _ran_on(out: Path) -> set[str]:
    """The Ray nodes the trials reported from (Tune's result.json of each trial)."""
    nodes = set()
    for result in (out / "ray").rglob("result.json"):
        lines = [json.loads(line) for line in result.read_text().splitlines()]
        nodes |= {line["node_id"] for line in lines if "node_id" in line}
    return nodes


HANG_GUARD = 1200.0
"""[s] the longest the kill test waits for two trials to run at once before it calls the sweep hung"""


def test_a_sweep_across_nodes_equals_the_local_engine_and_survives_a_node_killed(
    cluster, tmp_path, fixture_log
):
    head_and_worker, worker = cluster
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP.format(log=fixture_log))
    local = _sweep(["--config", str(sweep), "--out", str(tmp_path / "local"), "--workers", "2"])
    assert local.returncode == 0, local.stderr
    expected = _records(tmp_path / "local")
    assert expected.height == 4 and (expected["status"] == "ok").all()

    # On the cluster, kill the worker node while two trials run (one of them is on it).
    out = tmp_path / "ray"
    command = [sys.executable, "-m", "learners.cli", "sweep", "--quiet", "--config", str(sweep),
               "--out", str(out), "--engine", "ray", "--workers", "2"]  # fmt: skip
    driver = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    trials = out / "trials"
    # Wait for the event (a trial finished and two run), not for the clock: a busy machine starts Ray
    # and its trials late. HANG_GUARD only stops a sweep that never gets there from hanging CI.
    began = time.monotonic()
    while driver.poll() is None and time.monotonic() - began < HANG_GUARD:
        folders = [p for p in trials.glob("*")] if trials.is_dir() else []
        done = [p for p in folders if (p / "trial.json").is_file()]
        if done and len(folders) - len(done) >= 2:
            break
        time.sleep(0.2)
    else:
        driver.kill()
        _, err = driver.communicate()
        pytest.fail(
            f"the sweep ended (or hung) before two trials ran at once on the two nodes: {err[-2000:]}"
        )
    finished = {p.name: json.loads((p / "trial.json").read_text()) for p in done}
    head_and_worker.remove_node(worker)
    _, err = driver.communicate(timeout=HANG_GUARD)
    first = pl.read_csv(out / "trials.csv").sort("id")
    failed = first.filter(pl.col("status") == "failed").height
    assert failed >= 1, first  # the killed node's trial
    assert driver.returncode == 2 and f"{failed} of 4 trials failed" in err, err  # said, not success
    for name, record in finished.items():  # nothing finished before the kill is lost or changed
        assert json.loads((trials / name / "trial.json").read_text()) == record

    head_and_worker.add_node(num_cpus=1)
    head_and_worker.wait_for_nodes()
    retried = _sweep(
        ["--config", str(sweep), "--out", str(out), "--engine", "ray", "--workers", "2", "--retry-failed"]
    )
    assert retried.returncode == 0, retried.stderr
    assert_frame_equal(_records(out), expected)  # trial for trial, the local engine's numbers
    assert len(_ran_on(out)) >= 2, "the trials all ran on one node"
    # Seeds matter (the comparison is not of constants): seed 0 and 1 differ in every setting.
    by_seed = expected.pivot("seed", index="setting", values="heldout_loss")
    assert (by_seed["0"] != by_seed["1"]).all()
    # Tune received each trial's metrics as it trained (what its searchers and schedulers act on):
    # at every evaluation (steps 50, 100, 150), then the trial's final numbers.
    for result in (out / "ray").rglob("result.json"):
        lines = [json.loads(line) for line in result.read_text().splitlines()]
        steps = [r["training_step"] for r in lines if "training_step" in r]
        if lines and lines[-1].get("status_ok"):  # the killed trial may have reported nothing
            assert steps[:3] == [50, 100, 150], steps


def test_a_collection_across_nodes_equals_the_local_engine(cluster, tmp_path):
    common = ("bicycle", "--episodes", "8", "--seed", "3", "--quiet", "--workers", "2")
    local = run_cli("collectors.cli", *common, "--out", str(tmp_path / "local"))
    on_ray = run_cli("collectors.cli", *common, "--out", str(tmp_path / "ray"), "--engine", "ray")
    assert local.returncode == 0 and on_ray.returncode == 0, on_ray.stderr
    assert_frame_equal(read_log(tmp_path / "local").steps, read_log(tmp_path / "ray").steps)
    assert_frame_equal(read_log(tmp_path / "local").episodes, read_log(tmp_path / "ray").episodes)
