"""Every bad input gets one clear line and exit code 2, and leaves no file behind.

Each case runs a command's real ``main`` in-process (the same code the console scripts run), in an
empty working folder, with its inputs made in another folder. A case passes when the command exits
with 2, prints exactly one line on stderr (``PROG: error: ...``, no traceback) and the working folder
is still empty afterwards.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis.cli import main as report_main
from collectors.cli import main as collect_main
from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
from learners.cli import main as learn_main
from lfbl_data.cli import run_command
from lfbl_data.config import load_config
from tests.helpers import FIXTURES, ROOT

MAINS: dict[str, Callable[[list[str]], int]] = {
    "lfbl-collect": collect_main,
    "lfbl-learn": learn_main,
    "lfbl-report": report_main,
}


def invoke(prog: str, argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = MAINS[prog](argv)
        except SystemExit as exit_:  # argparse's own refusals
            code = exit_.code if isinstance(exit_.code, int) else 1
    return code, out.getvalue(), err.getvalue()


def _write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """Input files the cases point at (never inside a case's working folder)."""
    d = tmp_path_factory.mktemp("inputs")
    shutil.copy(FIXTURES / "bicycle_small.mcap", d / "log.mcap")
    tiny = load_config(CarRacingCollectConfig, overrides=["episodes=2", "steps=5"])
    collect_carracing(tiny, d / "carracing_tiny.mcap", progress=False)  # too short to learn from
    (d / "image.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8)
    (d / "notes.mcap").write_text("time,x\n0,1\n")
    (d / "binary.toml").write_bytes(bytes(range(256)))
    (d / "garbage.pt").write_bytes(b"not a torch file" * 10)
    (d / "empty").mkdir()
    (d / "empty.mcap").write_bytes(b"")
    (d / "folder.mcap").mkdir()
    good = {"kind": "structured-linear", "features": ["one", "V"], "offset": [[0, 0], [0, 0]]}
    good["gain"] = [[[0, 0], [0, 0]], [[0, 0], [0, 0]]]
    _write_json(d / "types.json", {**good, "offset": "zero"})
    _write_json(d / "shape.json", {**good, "offset": [[0, 0, 0], [0, 0, 0]]})
    _write_json(d / "nan.json", {**good, "gain": [[[float("nan"), 0], [0, 0]], [[0, 0], [0, 0]]]})
    _write_json(d / "huge.json", {**good, "gain": [[[1e300, 0], [0, 0]], [[0, 0], [0, 0]]]})
    _write_json(d / "features.json", {**good, "features": ["one", "warp_speed"]})
    _write_json(d / "kind.json", {**good, "kind": "neural-magic"})
    _write_json(d / "lag.json", {**good, "features": ["one", "prev_gas"]})  # CarRacing's lag features
    (d / "policy").mkdir()
    _write_json(
        d / "policy" / "correction.json",
        {"kind": "residual-policy", "features": ["V"], "policy": "policy.pt2", "action_scale": [1, 1]},
    )
    shutil.copy(d / "garbage.pt", d / "policy" / "policy.pt2")
    (d / "nopolicy").mkdir()
    shutil.copy(d / "policy" / "correction.json", d / "nopolicy" / "correction.json")
    (d / "other_model").mkdir()
    _write_json(
        d / "other_model" / "correction.json",
        {"kind": "residual-policy", "features": ["V", "sin_beta", "cos_beta"], "policy": "policy.pt2"}
        | {"action_scale": [1, 1]},
    )
    shutil.copy(FIXTURES / "pedal_net.pt2", d / "other_model" / "policy.pt2")  # takes 2 inputs, not 3
    sweep = 'learner = "lstsq"\nlog = "log.mcap"\nseeds = [0, 1]\n[grid]\nholdout = [0.2, 0.3]\n'
    (d / "sweep_key.toml").write_text(sweep.replace("holdout = [", "hold_out = ["))
    (d / "sweep_seeds.toml").write_text(sweep.replace("seeds = [0, 1]", "seeds = [0, 0]"))
    (d / "sweep_log_uniform.toml").write_text(
        sweep + 'search = "random"\n[random]\nridge = { log_uniform = [-1, 1] }\n'
    )
    (d / "sweep_value.toml").write_text(sweep.replace("[0.2, 0.3]", "[0.2, 1.5]"))
    asha = 'learner = "sac"\nlog = "log.mcap"\nscheduler = "asha"\n[base]\nselect = "last"\n'
    (d / "sweep_asha_last.toml").write_text(asha)
    (d / "sweep_fixed_ok.toml").write_text(sweep)
    (d / "late_waypoint.toml").write_text("steps = 100\n[task]\nwaypoints = [[150, 1.0, 1.0]]\n")
    (d / "sweep_cuda.toml").write_text('learner = "sac"\nlog = "log.mcap"\n[base]\ndevice = "cuda"\n')
    _fitted_elsewhere(d)
    _foreign_files(d)
    (d / "drives" / "car_00").mkdir(parents=True)  # a tyre drive's bag, there before
    mixed = d / "mixed"
    mixed.mkdir()
    shutil.copy(FIXTURES / "bicycle_small.mcap", mixed / "a.mcap")
    code, _, err = invoke(
        "lfbl-collect",
        ["bicycle", "--out", str(mixed / "b.mcap"), "--episodes", "2", "--quiet", "--set", "plant.l_r=2.0"],
    )
    assert code == 0, err
    return d


def _fitted_elsewhere(d: Path) -> None:
    """A least-squares correction fitted on the fixture log, and copies that say they were fitted on
    CarRacing, on a recorded car, and for another nominal model."""
    code, _, err = invoke("lfbl-learn", ["lstsq", "--log", str(d / "log.mcap"), "--out", str(d / "fit")])
    assert code == 0, err
    spec = json.loads((d / "fit" / "correction.json").read_text())
    for name, change in (
        ("fit_carracing", {"plant": "carracing"}),
        ("fit_recorded", {"plant": "recorded"}),
        ("fit_other_model", {"model": {**spec["fitted_for"]["model"], "l_r": 0.8}}),
        ("fit_other_model_2", {"model": {**spec["fitted_for"]["model"], "l_r": 0.8}}),
    ):
        (d / name).mkdir()
        _write_json(d / name / "correction.json", {**spec, "fitted_for": {**spec["fitted_for"], **change}})


def _foreign_files(d: Path) -> None:
    """Files that are no lfbl log: another program's MCAP (one on lfbl's step topic), a FIFO, a
    symbolic-link loop, a TOML nested too deep, task files without a task."""
    from mcap.writer import Writer

    for name, topic in (("foreign.mcap", "/camera"), ("foreign_step.mcap", "/lfbl/step")):
        with open(d / name, "wb") as f:
            writer = Writer(f)
            writer.start()
            channel = writer.register_channel(
                topic, "json", writer.register_schema("Image", "jsonschema", b"{}")
            )
            writer.add_message(channel, 1, b"{}", 1)
            writer.finish()
    os.mkfifo(d / "fifo.mcap")
    (d / "loop_a.mcap").symlink_to(d / "loop_b.mcap")
    (d / "loop_b.mcap").symlink_to(d / "loop_a.mcap")
    (d / "deep.toml").write_text("v = " + "[" * 200_000 + "]" * 200_000 + "\n")
    (d / "empty_task.toml").write_text("")
    (d / "no_task.toml").write_text('name = "mine"\nsteps = 300\n')
    (d / "same_step.toml").write_text("steps = 250\n[task]\nwaypoints = [[100, 1.0, 1.0], [100, 2.0, 2.0]]\n")


@pytest.fixture(scope="module")
def sac_run(inputs) -> Path:
    """A finished tiny offline SAC run to resume from (each resume case damages a copy)."""
    out = inputs / "sac"
    code, _, err = invoke(
        "lfbl-learn",
        [
            *("sac", "--log", str(inputs / "log.mcap"), "--out", str(out), "--steps", "20", "--quiet"),
            *("--set", "eval_every=10", "--set", "checkpoint_every=10", "--set", "batch_size=16"),
        ],
    )
    assert code == 0, err
    return out


COLLECT = ["bicycle", "--out", "o.mcap", "--quiet"]
RACING = ["carracing", "--out", "o.mcap", "--quiet"]
SAC = ["sac", "--log", "{in}/log.mcap", "--out", "sac", "--quiet"]
LSTSQ = ["lstsq", "--log", "{in}/log.mcap", "--out", "lstsq"]

TYRE = ["tyre", "--out", "drives", "--cars", "1", "--quiet"]
CASES: list[tuple[str, str, list[str]]] = [
    # lfbl-collect tyre: settings outside their domains, an .mcap for the folder, a drive existing
    ("tyre model unknown", "lfbl-collect", [*TYRE, "--set", "model=bicycle"]),
    ("tyre vehicle 4", "lfbl-collect", [*TYRE, "--set", "vehicle=4"]),
    ("tyre cars zero", "lfbl-collect", [*TYRE, "--cars", "0"]),
    ("tyre drive too short", "lfbl-collect", [*TYRE, "--set", "seconds=2"]),
    ("tyre imu past the drive's rate", "lfbl-collect", [*TYRE, "--set", "imu_rate=1000"]),
    ("tyre stop reversed", "lfbl-collect", [*TYRE, "--set", "stop=[0.6,0.5]"]),
    ("tyre noise negative", "lfbl-collect", [*TYRE, "--set", "imu_noise=[-1,0]"]),
    ("tyre seed negative", "lfbl-collect", [*TYRE, "--seed", "-1"]),
    ("tyre out a file", "lfbl-collect", ["tyre", "--out", "drives.mcap", "--quiet"]),
    ("tyre bags exist", "lfbl-collect", ["tyre", "--out", "{in}/drives", "--cars", "1", "--quiet"]),
    # lfbl-collect bicycle: settings outside their domains
    ("dt zero", "lfbl-collect", [*COLLECT, "--set", "dt=0"]),
    ("dt negative", "lfbl-collect", [*COLLECT, "--set", "dt=-0.02"]),
    ("dt nan", "lfbl-collect", [*COLLECT, "--set", "dt=nan"]),
    ("dt inf", "lfbl-collect", [*COLLECT, "--set", "dt=inf"]),
    ("dt text", "lfbl-collect", [*COLLECT, "--set", "dt=fast"]),
    ("episodes negative", "lfbl-collect", [*COLLECT, "--episodes", "-1"]),
    ("episodes zero", "lfbl-collect", [*COLLECT, "--episodes", "0"]),
    ("episodes huge", "lfbl-collect", [*COLLECT, "--episodes", "1000000000000"]),
    ("episodes text", "lfbl-collect", [*COLLECT, "--episodes", "many"]),
    ("batch zero", "lfbl-collect", [*COLLECT, "--set", "batch=0"]),
    ("batch × steps", "lfbl-collect", [*COLLECT, "--episodes", "100", "--set", "batch=65536", "--set", "steps=1000000"]),
    ("seed negative", "lfbl-collect", [*COLLECT, "--seed", "-5"]),
    ("seed float", "lfbl-collect", [*COLLECT, "--set", "seed=1.5"]),
    ("steps zero", "lfbl-collect", [*COLLECT, "--set", "steps=0"]),
    ("pose_every zero", "lfbl-collect", [*COLLECT, "--set", "pose_every=0"]),
    ("reversed range", "lfbl-collect", [*COLLECT, "--set", "initial.V=[0.5,0.1]"]),
    ("range of one", "lfbl-collect", [*COLLECT, "--set", "initial.V=[0.5]"]),
    ("slip range past π/2", "lfbl-collect", [*COLLECT, "--set", "initial.beta=[-2,2]"]),
    ("l_r inf", "lfbl-collect", [*COLLECT, "--set", "plant.l_r=inf"]),
    ("l_r zero", "lfbl-collect", [*COLLECT, "--set", "plant.l_r=0"]),
    ("gain zero", "lfbl-collect", [*COLLECT, "--set", "plant.accel_gain=0"]),
    ("beta_max past π/2", "lfbl-collect", [*COLLECT, "--set", "controller.beta_max=2"]),
    ("noise of one channel", "lfbl-collect", [*COLLECT, "--set", "exploration.input_noise=[0.1]"]),
    ("negative noise", "lfbl-collect", [*COLLECT, "--set", "exploration.input_noise=[-1,0]"]),
    ("task start short", "lfbl-collect", [*COLLECT, "--set", "task.start=[1,2]"]),
    ("waypoint short", "lfbl-collect", [*COLLECT, "--set", "task.waypoints=[[1,2]]"]),
    ("waypoint past the end", "lfbl-collect", [*COLLECT, "--set", 'policy="planner"', "--set", "task.waypoints=[[400,1,1]]"]),
    ("unknown key", "lfbl-collect", [*COLLECT, "--set", "plant.wheels=4"]),
    ("override without =", "lfbl-collect", [*COLLECT, "--set", "dt"]),
    ("table as value", "lfbl-collect", [*COLLECT, "--set", "plant=1"]),
    ("unknown policy", "lfbl-collect", [*COLLECT, "--policy", "teleport"]),
    ("infeasible plan", "lfbl-collect", [*COLLECT, "--policy", "planner", "--set", "planner.v_max=0.1"]),
    ("workers zero", "lfbl-collect", [*COLLECT, "--workers", "0"]),
    ("ray engine into one file", "lfbl-collect", ["bicycle", "--out", "o.mcap", "--engine", "ray", "--quiet"]),
    ("unknown engine", "lfbl-collect", [*COLLECT, "--engine", "spark"]),
    ("out not mcap", "lfbl-collect", ["bicycle", "--out", "o.txt", "--quiet"]),
    ("out is a folder", "lfbl-collect", ["bicycle", "--out", "{in}/folder.mcap", "--quiet"]),
    ("out under a file", "lfbl-collect", ["bicycle", "--out", "{in}/image.png/x.mcap", "--quiet"]),
    ("recover into a file's folder", "lfbl-collect", ["recover", "{in}/log.mcap", "{in}/image.png/r.mcap"]),
    ("learner out under a file", "lfbl-learn", ["lstsq", "--log", "{in}/log.mcap", "--out", "{in}/image.png/l"]),
    ("sweep out under a file", "lfbl-learn", ["sweep", "--config", "{in}/sweep_fixed_ok.toml", "--out", "{in}/image.png/s"]),
    ("binary config", "lfbl-collect", [*COLLECT, "--config", "{in}/binary.toml"]),
    ("missing config", "lfbl-collect", [*COLLECT, "--config", "{in}/none.toml"]),
    ("folder as config", "lfbl-collect", [*COLLECT, "--config", "{in}/empty"]),
    ("empty vary", "lfbl-collect", ["bicycle", "--out", "dir", "--vary", "plant.l_r=[]", "--quiet"]),
    ("vary out of domain", "lfbl-collect", ["bicycle", "--out", "dir", "--vary", "plant.l_r=[1,-1]", "--quiet"]),
    # lfbl-collect --controller: corrections that are not what lfbl-learn writes
    ("missing correction", "lfbl-collect", [*COLLECT, "--controller", "{in}/none.json"]),
    ("correction of wrong types", "lfbl-collect", [*COLLECT, "--controller", "{in}/types.json"]),
    ("correction of wrong shape", "lfbl-collect", [*COLLECT, "--controller", "{in}/shape.json"]),
    ("correction with NaN", "lfbl-collect", [*COLLECT, "--controller", "{in}/nan.json"]),
    ("correction of 1e300", "lfbl-collect", [*COLLECT, "--controller", "{in}/huge.json"]),
    ("correction unknown feature", "lfbl-collect", [*COLLECT, "--controller", "{in}/features.json"]),
    ("correction unknown kind", "lfbl-collect", [*COLLECT, "--controller", "{in}/kind.json"]),
    ("lag correction on the bicycle", "lfbl-collect", [*COLLECT, "--controller", "{in}/lag.json"]),
    ("correction for the pursuit", "lfbl-collect", [*RACING, "--policy", "pursuit", "--controller", "{in}/lag.json"]),
    ("correction not JSON", "lfbl-collect", [*COLLECT, "--controller", "{in}/image.png"]),
    ("garbage policy.pt2", "lfbl-collect", [*COLLECT, "--controller", "{in}/policy"]),
    ("missing policy.pt2", "lfbl-collect", [*COLLECT, "--controller", "{in}/nopolicy"]),
    ("policy of another model", "lfbl-collect", [*COLLECT, "--controller", "{in}/other_model"]),
    # lfbl-collect carracing
    ("stack without net", "lfbl-collect", [*RACING, "--policy", "stack"]),
    ("pedal holds on hold-random", "lfbl-collect", [*RACING, "--set", "pedal_holds=0.3"]),
    ("correction weight without a correction", "lfbl-collect", [*RACING, "--set", "correction_weight=0.5"]),
    ("pedal holds out of range", "lfbl-collect", [*RACING, "--policy", "stack", "--set", "pedal_holds=1.5"]),
    ("missing net", "lfbl-collect", [*RACING, "--policy", "stack", "--preprocess", "{in}/none.pt"]),
    ("garbage net", "lfbl-collect", [*RACING, "--policy", "stack", "--preprocess", "{in}/garbage.pt"]),
    ("track seeds text", "lfbl-collect", [*RACING, "--track-seeds", "5-a"]),
    ("track seeds reversed", "lfbl-collect", [*RACING, "--track-seeds", "9-3"]),
    ("pedal_max zero", "lfbl-collect", [*RACING, "--set", "pedal_max=0"]),
    ("steer_max over 1", "lfbl-collect", [*RACING, "--set", "steer_max=2"]),
    ("horizon one", "lfbl-collect", [*RACING, "--set", "stack.horizon=1"]),
    # lfbl-collect recover
    ("recover missing", "lfbl-collect", ["recover", "{in}/none.mcap", "r.mcap"]),
    ("recover a PNG", "lfbl-collect", ["recover", "{in}/image.png", "r.mcap"]),
    ("recover an empty file", "lfbl-collect", ["recover", "{in}/empty.mcap", "r.mcap"]),
    ("recover onto itself", "lfbl-collect", ["recover", "{in}/log.mcap", "{in}/log.mcap"]),
    ("recover onto a file", "lfbl-collect", ["recover", "{in}/log.mcap", "{in}/image.png"]),
    # lfbl-learn lstsq
    ("holdout 1.5", "lfbl-learn", [*LSTSQ, "--set", "holdout=1.5"]),
    ("holdout 1", "lfbl-learn", [*LSTSQ, "--set", "holdout=1.0"]),
    ("holdout 0", "lfbl-learn", [*LSTSQ, "--set", "holdout=0"]),
    ("no features", "lfbl-learn", [*LSTSQ, "--set", "features=[]"]),
    ("unknown feature", "lfbl-learn", [*LSTSQ, "--set", 'features=["warp"]']),
    ("repeated feature", "lfbl-learn", [*LSTSQ, "--set", 'features=["V","V"]']),
    ("lag feature on a bicycle log", "lfbl-learn", [*LSTSQ, "--set", 'features=["one","prev_gas"]']),
    ("SAC: unknown feature", "lfbl-learn", [*SAC, "--steps", "10", "--set", 'problem.features=["warp"]']),
    ("SAC: lag feature on a bicycle log", "lfbl-learn", [*SAC, "--steps", "10", "--set", 'problem.features=["V","prev_gas"]']),
    ("ridge negative", "lfbl-learn", [*LSTSQ, "--set", "ridge=-1"]),
    ("unknown target", "lfbl-learn", [*LSTSQ, "--set", 'target="future"']),
    ("ensemble of one", "lfbl-learn", ["ensemble", "--members", "{in}/policy", "--log", "{in}/log.mcap", "--out", "e"]),
    ("ensemble of missing", "lfbl-learn", ["ensemble", "--members", "{in}/none", "{in}/nothing", "--log", "{in}/log.mcap", "--out", "e"]),
    ("missing log", "lfbl-learn", ["lstsq", "--log", "{in}/none.mcap", "--out", "lstsq"]),
    ("PNG as log", "lfbl-learn", ["lstsq", "--log", "{in}/image.png", "--out", "lstsq"]),
    ("text as log", "lfbl-learn", ["lstsq", "--log", "{in}/notes.mcap", "--out", "lstsq"]),
    ("empty folder as log", "lfbl-learn", ["lstsq", "--log", "{in}/empty", "--out", "lstsq"]),
    ("mixed plants as log", "lfbl-learn", ["lstsq", "--log", "{in}/mixed", "--out", "lstsq"]),
    ("out is a file", "lfbl-learn", ["lstsq", "--log", "{in}/log.mcap", "--out", "{in}/image.png"]),
    # lfbl-learn sac
    ("batch_size zero", "lfbl-learn", [*SAC, "--set", "batch_size=0"]),
    ("eval_every zero", "lfbl-learn", [*SAC, "--set", "eval_every=0"]),
    ("checkpoint_every zero", "lfbl-learn", [*SAC, "--set", "checkpoint_every=0"]),
    ("learning rate nan", "lfbl-learn", [*SAC, "--set", "actor_learning_rate=nan"]),
    ("no hidden units", "lfbl-learn", [*SAC, "--set", "hidden_units=[]"]),
    ("steps negative", "lfbl-learn", [*SAC, "--steps", "-5"]),
    ("reward scale negative", "lfbl-learn", [*SAC, "--set", "problem.reward_scale=-1"]),
    ("gamma 2", "lfbl-learn", [*SAC, "--set", "gamma=2"]),
    ("residual scale of one", "lfbl-learn", [*SAC, "--set", "problem.residual_scale=[1]"]),
    ("offline structured", "lfbl-learn", [*SAC, "--set", 'problem.framing="structured"']),
    ("sac without log", "lfbl-learn", ["sac", "--out", "sac"]),
    ("threads zero", "lfbl-learn", [*SAC, "--threads", "0"]),
    ("threads beyond the cores", "lfbl-learn", [*SAC, "--threads", "100000"]),
    ("resume a missing run", "lfbl-learn", ["sac", "--resume", "{in}/none"]),
    ("resume with --log", "lfbl-learn", ["sac", "--resume", "{in}/sac", "--log", "{in}/log.mcap"]),
    ("ensemble of one member twice", "lfbl-learn", ["ensemble", "--members", "{in}/policy", "{in}/policy", "--log", "{in}/log.mcap", "--out", "e"]),
    # lfbl-learn preprocess and sweep
    ("preprocess a bicycle log", "lfbl-learn", ["preprocess", "--log", "{in}/log.mcap", "--out", "pre"]),
    ("preprocess a log of too few holds", "lfbl-learn", ["preprocess", "--log", "{in}/carracing_tiny.mcap", "--out", "pre"]),
    ("lstsq on too few steps", "lfbl-learn", ["lstsq", "--log", "{in}/carracing_tiny.mcap", "--out", "l"]),
    ("preprocess hidden zero", "lfbl-learn", ["preprocess", "--log", "{in}/log.mcap", "--out", "pre", "--set", "hidden=0"]),
    ("sweep unknown key", "lfbl-learn", ["sweep", "--config", "{in}/sweep_key.toml", "--out", "sw"]),
    ("sweep repeated seeds", "lfbl-learn", ["sweep", "--config", "{in}/sweep_seeds.toml", "--out", "sw"]),
    ("sweep log_uniform below 0", "lfbl-learn", ["sweep", "--config", "{in}/sweep_log_uniform.toml", "--out", "sw"]),
    ("sweep value out of domain", "lfbl-learn", ["sweep", "--config", "{in}/sweep_value.toml", "--out", "sw"]),
    ("sweep file missing", "lfbl-learn", ["sweep", "--config", "{in}/none.toml", "--out", "sw"]),
    ("sweep ASHA without validation", "lfbl-learn", ["sweep", "--config", "{in}/sweep_asha_last.toml", "--out", "sw", "--engine", "ray"]),
    ("sweep on cuda on Ray", "lfbl-learn", ["sweep", "--config", "{in}/sweep_cuda.toml", "--out", "sw", "--engine", "ray"]),
    ("sweep workers zero", "lfbl-learn", ["sweep", "--config", "{in}/sweep_key.toml", "--out", "sw", "--workers", "0"]),
    # a correction, policy or ensemble used where it does not fit (issue 27)
    ("correction of another model", "lfbl-collect", [*COLLECT, "--controller", "{in}/fit", "--set", "model.l_r=1.0"]),
    ("correction says another model", "lfbl-collect", [*COLLECT, "--controller", "{in}/fit_other_model"]),
    ("correction fitted on CarRacing", "lfbl-collect", [*COLLECT, "--controller", "{in}/fit_carracing"]),
    ("correction fitted on a recorded car", "lfbl-collect", [*COLLECT, "--controller", "{in}/fit_recorded"]),
    ("ensemble of two models", "lfbl-learn", ["ensemble", "--members", "{in}/fit", "{in}/fit_other_model", "--log", "{in}/log.mcap", "--out", "e"]),
    ("ensemble for another log's model", "lfbl-learn", ["ensemble", "--members", "{in}/fit_other_model", "{in}/fit_other_model_2", "--log", "{in}/log.mcap", "--out", "e"]),
    ("random policy with task settings", "lfbl-collect", [*COLLECT, "--set", "task.waypoints=[[100,1,1]]", "--set", "planner.v_max=0.5"]),
    ("planner with exploration settings", "lfbl-collect", [*COLLECT, "--policy", "planner", "--set", "exploration.v_max=2"]),
    ("open-loop planner with a tracker setting", "lfbl-collect", [*COLLECT, "--policy", "planner", "--set", "tracker.position_weight=3"]),
    ("two waypoints at one step", "lfbl-collect", [*COLLECT, "--policy", "planner", "--set", "task.waypoints=[[100,1,1],[100,2,2]]"]),
    ("vary one key twice", "lfbl-collect", ["bicycle", "--out", "fan", "--quiet", "--vary", "plant.l_r=[1.0,1.2]", "--vary", "plant.l_r=[0.8]"]),
    ("config nested too deep", "lfbl-collect", [*COLLECT, "--config", "{in}/deep.toml"]),
    ("config from a device", "lfbl-collect", [*COLLECT, "--config", "/dev/zero"]),
    ("config from a FIFO", "lfbl-learn", [*LSTSQ, "--config", "{in}/fifo.mcap"]),
    ("task from a device", "lfbl-learn", [*LSTSQ, "--task", "/dev/zero"]),
    ("sweep file from a FIFO", "lfbl-learn", ["sweep", "--config", "{in}/fifo.mcap", "--out", "sw"]),
    ("set nested too deep", "lfbl-collect", [*COLLECT, "--set", "dt=" + "[" * 100_000]),
    ("task file empty", "lfbl-learn", [*LSTSQ, "--task", "{in}/empty_task.toml"]),
    ("task file without a task", "lfbl-learn", [*LSTSQ, "--task", "{in}/no_task.toml"]),
    ("task nested too deep", "lfbl-learn", [*LSTSQ, "--task", "{in}/deep.toml"]),
    ("report a task with two waypoints at one step", "lfbl-report", ["{in}/log.mcap", "--task", "{in}/same_step.toml"]),
    ("recover another program's MCAP", "lfbl-collect", ["recover", "{in}/foreign.mcap", "r.mcap"]),
    ("recover a FIFO", "lfbl-collect", ["recover", "{in}/fifo.mcap", "r.mcap"]),
    ("recover a device", "lfbl-collect", ["recover", "/dev/zero", "r.mcap"]),
    ("recover a symlink loop", "lfbl-collect", ["recover", "{in}/loop_a.mcap", "r.mcap"]),
    ("recover a folder", "lfbl-collect", ["recover", "{in}/empty", "r.mcap"]),
    ("learn from a FIFO", "lfbl-learn", ["lstsq", "--log", "{in}/fifo.mcap", "--out", "l"]),
    ("learn from a device", "lfbl-learn", ["lstsq", "--log", "/dev/zero", "--out", "l"]),
    ("learn from a foreign MCAP on lfbl's step topic", "lfbl-learn", ["lstsq", "--log", "{in}/foreign_step.mcap", "--out", "l"]),
    ("lstsq over a finished run", "lfbl-learn", ["lstsq", "--log", "{in}/log.mcap", "--out", "{in}/fit"]),
    ("sac over a finished lstsq run", "lfbl-learn", [*SAC[:4], "{in}/fit", "--quiet"]),
    # lfbl-report
    ("report an empty folder", "lfbl-report", ["{in}/empty"]),
    ("report mixed logs", "lfbl-report", ["{in}/mixed"]),
    ("report a missing path", "lfbl-report", ["{in}/none"]),
    ("report a PNG", "lfbl-report", ["{in}/image.png"]),
    ("report a text file", "lfbl-report", ["{in}/notes.mcap"]),
    ("report nothing", "lfbl-report", []),
    ("report with a cache that is a file", "lfbl-report", ["{in}/log.mcap", "--cache", "{in}/image.png"]),
    ("report a task's waypoint past its end", "lfbl-report", ["{in}/log.mcap", "--task", "{in}/late_waypoint.toml"]),
]  # fmt: skip


@pytest.mark.parametrize(("name", "prog", "argv"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_no_file(name, prog, argv, inputs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    before = {p: p.lstat().st_mtime_ns for p in inputs.rglob("*")}
    code, _, err = invoke(prog, [a.replace("{in}", str(inputs)) for a in argv])
    lines = err.strip().splitlines()
    assert code == 2, f"{name}: exit {code}\n{err}"
    assert len(lines) == 1 and lines[0].startswith(f"{prog}"), f"{name}: stderr was\n{err}"
    assert "error" in lines[0] and "Traceback" not in err
    assert list(tmp_path.iterdir()) == [], f"{name} left {list(tmp_path.iterdir())}"
    assert {p: p.lstat().st_mtime_ns for p in inputs.rglob("*") if p in before} == before, name
    assert not [p for p in inputs.rglob("*") if p not in before], f"{name} wrote into the inputs"


RESUME_CASES = [
    (
        "another learner's run",
        ["direct", "--resume", "{run}"],
        "holds an lfbl-learn sac run, not a direct run",
    ),
    ("offline as online", ["sac", "--resume", "{run}", "--mode", "online"], "not mode 'offline' → 'online'"),
    ("another setting", ["sac", "--resume", "{run}", "--set", "batch_size=64"], "not batch_size 16 → 64"),
    (
        "with --overwrite",
        ["sac", "--resume", "{run}", "--overwrite"],
        "drop --log, --out, --config, --overwrite",
    ),
    ("a new run into it", [*SAC[:4], "{run}"], "already holds a finished lfbl-learn sac run"),
]


@pytest.mark.parametrize(("name", "argv", "says"), RESUME_CASES, ids=[c[0] for c in RESUME_CASES])
def test_a_run_folder_is_resumed_only_as_it_began(name, argv, says, sac_run, inputs):
    before = {p: p.lstat().st_mtime_ns for p in sac_run.rglob("*")}
    code, _, err = invoke(
        "lfbl-learn", [a.replace("{run}", str(sac_run)).replace("{in}", str(inputs)) for a in argv]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err, err
    assert {p: p.lstat().st_mtime_ns for p in sac_run.rglob("*")} == before


def _damage(run: Path, name: str) -> None:
    path = run / "checkpoints" / "latest" / name
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])


@pytest.mark.parametrize(
    "damaged", ["model.pt", "state.json", "buffer.npz", "rng.pt", "inputs.json", "log", "step", "grad_step"]
)
def test_resume_refuses_a_damaged_checkpoint_or_a_changed_log(damaged, sac_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(sac_run, run)
    log = tmp_path / "log.mcap"
    shutil.copy(FIXTURES / "bicycle_small.mcap", log)
    inputs = json.loads((run / "inputs.json").read_text())
    (run / "inputs.json").write_text(json.dumps({**inputs, "log": str(log)}))
    if damaged == "inputs.json":
        (run / "inputs.json").write_text("{")
    elif damaged in ("step", "grad_step"):  # a state that parses but no run could have written
        state = run / "checkpoints" / "latest" / "state.json"
        state.write_text(json.dumps({**json.loads(state.read_text()), damaged: -1}))
    elif damaged == "log":
        data = bytearray(log.read_bytes())
        data[len(data) // 2] ^= 0xFF  # a different log at the same path
        log.write_bytes(bytes(data))
    else:
        _damage(run, damaged)
    code, _, err = invoke("lfbl-learn", ["sac", "--resume", str(run), "--steps", "30", "--quiet"])
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "cannot resume" in err


def test_resume_refuses_a_checkpoint_copied_from_another_run(sac_run, inputs, tmp_path):
    """A SAC checkpoint of other layer sizes copied into a run resumed, or failed as "damaged"
    (issue #40, item 5): each checkpoint now records its log and settings."""
    other = tmp_path / "other"
    argv = ["sac", "--log", str(inputs / "log.mcap"), "--out", str(other), "--steps", "20", "--quiet"]
    argv += ["--set", "eval_every=10", "--set", "checkpoint_every=10", "--set", "batch_size=16"]
    code, _, err = invoke("lfbl-learn", [*argv, "--set", "hidden_units=[32, 32]"])
    assert code == 0, err
    run = tmp_path / "run"
    shutil.copytree(sac_run, run)
    (run / "evaluation.json").unlink()
    shutil.rmtree(run / "checkpoints")
    shutil.copytree(other / "checkpoints", run / "checkpoints")
    code, _, err = invoke("lfbl-learn", ["sac", "--resume", str(run), "--steps", "30", "--quiet"])
    assert code == 2 and "was trained on other settings (hidden_units)" in err, err


def test_resume_of_an_intact_run_still_works(sac_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(sac_run, run)
    code, _, err = invoke("lfbl-learn", ["sac", "--resume", str(run), "--steps", "30", "--quiet"])
    assert code == 0, err
    assert np.isfinite(json.loads((run / "evaluation.json").read_text())["heldout_loss"]["learned"])
    assert pl.read_csv(run / "metrics.csv")["step"].to_list() == [0, 10, 20, 30]
    assert "steps = 30\n" in (run / "config.toml").read_text()  # it kept the old 20 (#40 item 2)


@pytest.mark.parametrize("cut", ["mid-row", "after the checkpoint"])
def test_resume_rewrites_metrics_to_the_checkpoint(cut, sac_run, tmp_path):
    """A metrics.csv cut mid-row by a kill, or holding rows evaluated after the last checkpoint: the
    resumed run keeps the whole rows up to its checkpoint and writes each later step once."""
    run = tmp_path / "run"
    shutil.copytree(sac_run, run)
    state = run / "checkpoints" / "latest" / "state.json"
    assert json.loads(state.read_text())["step"] == 20
    text = (run / "metrics.csv").read_text()
    if cut == "mid-row":
        text = text[: text.rindex("\n20,") + 6]  # the kill left half of step 20's row
    else:
        text += text.splitlines()[-1].replace("20,", "25,", 1) + "\n"  # a row the checkpoint never saw
    (run / "metrics.csv").write_text(text)
    code, _, err = invoke("lfbl-learn", ["sac", "--resume", str(run), "--steps", "30", "--quiet"])
    assert code == 0, err
    steps = pl.read_csv(run / "metrics.csv")["step"].to_list()
    assert steps == [0, 10, 20, 30], steps
    intact = pl.read_csv(sac_run / "metrics.csv")
    assert_frame_equal(pl.read_csv(run / "metrics.csv").head(3), intact)  # step 20's row, as it was


@pytest.mark.slow
def test_a_refused_sweep_leaves_nothing_so_the_fixed_file_runs(inputs, tmp_path):
    out = tmp_path / "sw"
    code, _, err = invoke(
        "lfbl-learn", ["sweep", "--config", str(inputs / "sweep_key.toml"), "--out", str(out)]
    )
    assert code == 2 and not out.exists(), err
    fixed = inputs / "sweep_fixed.toml"
    fixed.write_text((inputs / "sweep_key.toml").read_text().replace("hold_out", "holdout"))
    try:
        code, _, err = invoke("lfbl-learn", ["sweep", "--config", str(fixed), "--out", str(out), "--quiet"])
    finally:
        fixed.unlink()
    assert code == 0, err
    assert len(list((out / "trials").iterdir())) == 4  # 2 settings × 2 seeds, none counted twice


def test_a_full_disk_is_one_line_and_the_episodes_before_it_stay_readable(tmp_path, monkeypatch):
    """The collector's file system fills up mid-run: one line naming the .part file, exit 2, and
    the .part holds the whole episodes written before, each equal to the same run's full log."""
    from lfbl_data import LogSalvageWarning, read_log
    from lfbl_data.mcap_file import ChunkWriter

    argv = ["bicycle", "--episodes", "12", "--seed", "3"]
    assert invoke("lfbl-collect", [*argv, "--out", str(tmp_path / "whole.mcap")])[0] == 0
    reference = read_log(tmp_path / "whole.mcap")
    write, calls = ChunkWriter._write, []

    def fill_up(self, data):
        calls.append(len(data))
        if sum(calls) > 60_000:  # the disk is full after about six episodes
            raise OSError(errno.ENOSPC, "No space left on device")
        write(self, data)

    monkeypatch.setattr(ChunkWriter, "_write", fill_up)
    code, _, err = invoke("lfbl-collect", [*argv, "--out", str(tmp_path / "full.mcap")])
    assert code == 2 and "Traceback" not in err, err
    (line,) = [line for line in err.splitlines() if "error" in line]  # after the closed progress bar
    assert err.rstrip().endswith(line)
    assert "full.mcap.part (No space left on device)" in line and "recover" in line
    with pytest.warns(LogSalvageWarning):
        kept = read_log(tmp_path / "full.mcap.part")
    assert 0 < kept.episodes.height < 12
    want = reference.steps.filter(pl.col("episode").is_in(kept.episodes["episode"].implode()))
    assert kept.steps.drop("complete").equals(want.drop("complete"))


@pytest.mark.parametrize(
    ("number", "advice"),
    [
        (errno.ENOSPC, "free space"),
        (errno.EDQUOT, "quota"),
        (errno.EROFS, "read-only"),
        (errno.EFBIG, "ulimit -f"),
        (errno.EBADF, "check the path"),
    ],
)
def test_every_os_error_is_one_line_naming_the_file(number, advice, capsys):
    def fails():
        raise OSError(number, os.strerror(number), "runs/x/metrics.csv")

    assert run_command("lfbl-learn", fails) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"lfbl-learn: error: {os.strerror(number)} on runs/x/metrics.csv: "), line
    assert advice in line


def _file_size_limit(kilobytes: int):
    """A preexec_fn: the child may write files of at most ``kilobytes`` (``ulimit -f``)."""
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (kilobytes * 1024, kilobytes * 1024))


@pytest.mark.parametrize(("learner", "kilobytes"), [("lstsq", 1), ("sac", 8), ("direct", 8)])
def test_a_write_the_disk_refuses_is_one_line_and_leaves_no_half_written_files(learner, kilobytes, tmp_path):
    """EFBIG (a file-size limit) in the middle of a learner: one line naming the file; no .tmp left,
    and a run with no checkpoint to resume from leaves none of its files."""
    import subprocess
    import sys

    out = tmp_path / "run"
    argv = [learner, "--log", str(FIXTURES / "bicycle_small.mcap"), "--out", str(out)]
    argv += ["--steps", "50", "--quiet"] if learner == "sac" else ["--quiet"] if learner == "direct" else []
    result = subprocess.run(
        [sys.executable, "-m", "learners.cli", *argv],
        capture_output=True, text=True, cwd=ROOT, preexec_fn=_file_size_limit(kilobytes),
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert f" on {out}" in line and ("ulimit -f" in line), line
    left = {p.relative_to(out).as_posix() for p in out.rglob("*")} - {".lfbl-learn.lock"}
    assert not [name for name in left if name.endswith(".tmp") or "incoming" in name], left
    if not (out / "checkpoint.pt").exists() and not (out / "checkpoints" / "latest").exists():
        assert not left, left


def test_a_cuda_sweep_on_the_local_engine_is_refused_where_torch_sees_no_gpu(inputs, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "sw"
    code, _, err = invoke(
        "lfbl-learn", ["sweep", "--config", str(inputs / "sweep_cuda.toml"), "--out", str(out)]
    )
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "sweep_cuda.toml': device = cuda" in err and "sees no CUDA device" in err
    assert not out.exists()


def test_a_second_learner_on_the_same_folder_is_refused_until_the_first_ends(inputs, tmp_path):
    """The first command holds the folder's lock while it runs; killed, it holds nothing."""
    import subprocess
    import sys

    out = tmp_path / "lstsq"
    holder = subprocess.Popen(
        [sys.executable, "-c", f"from learners.learner_folder import RunDir; run = RunDir({str(out)!r}); run.claim(); "
         "print('held', flush=True); import time; time.sleep(3600)"],  # killed below
        stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1],
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = invoke("lfbl-learn", ["lstsq", "--log", str(inputs / "log.mcap"), "--out", str(out)])
        assert code == 2 and "another command is writing" in err and len(err.strip().splitlines()) == 1, err
        assert not (out / "config.toml").exists()
    finally:
        holder.kill()
        holder.wait()
    code, _, err = invoke("lfbl-learn", ["lstsq", "--log", str(inputs / "log.mcap"), "--out", str(out)])
    assert code == 0, err
    assert (out / "correction.json").is_file()
