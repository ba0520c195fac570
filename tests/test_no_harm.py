"""No command destroys its input or writes outside its folder: an ensemble is refused the folder of a
member it averages, and a task's name cannot lead its files out of report/."""

from __future__ import annotations

import pytest

from collectors.collection.tasks import load_task
from lfbl_data.config import ConfigError
from tests.helpers import FIXTURES, run_cli
from tests.test_bad_inputs import invoke

LOG = str(FIXTURES / "bicycle_small.mcap")


def test_an_ensemble_is_refused_the_folder_of_one_of_its_members(tmp_path):
    for name, seed in (("a", "0"), ("b", "1")):
        code, _, err = invoke(
            "lfbl-learn", ["lstsq", "--log", LOG, "--out", str(tmp_path / name), "--set", f"seed={seed}"]
        )
        assert code == 0, err
    member = (tmp_path / "a" / "correction.json").read_bytes()
    argv = ["ensemble", "--members", str(tmp_path / "a"), str(tmp_path / "b"), "--log", LOG]
    code, _, err = invoke("lfbl-learn", [*argv, "--out", str(tmp_path / "a"), "--overwrite"])
    assert code == 2 and "would replace what it averages" in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "a" / "correction.json").read_bytes() == member  # nothing of the member touched
    code, _, err = invoke("lfbl-learn", [*argv, "--out", str(tmp_path / "ensemble")])
    assert code == 0, err


@pytest.mark.parametrize("name", ["../../escaped", "", "a/b", ".hidden", "with space"])
def test_a_task_name_that_is_not_a_plain_name_is_refused(tmp_path, name):
    path = tmp_path / "task.toml"
    path.write_text(f'name = "{name}"\nsteps = 100\n[task]\ngoal = [3.0, 3.0]\n')
    with pytest.raises(ConfigError, match="not a plain name"):
        load_task(path)
    path.write_text('name = "ok-name_2.1"\nsteps = 100\n[task]\ngoal = [3.0, 3.0]\n')
    assert load_task(path).name == "ok-name_2.1"


def test_sac_with_select_last_exports_its_last_policy_not_the_nominal(tmp_path):
    """With select = last no validation loss is kept; the export used to compare it (inf) with the
    nominal's and always fell back to the zero correction (issue #40, item 4)."""
    import json

    quick = ["--steps", "20", "--quiet", "--set", "batch_size=16", "--set", "eval_every=10"]
    out = tmp_path / "sac"
    code, _, err = invoke(
        "lfbl-learn", ["sac", "--log", LOG, "--out", str(out), *quick, "--set", "select=last"]
    )
    assert code == 0, err
    spec = json.loads((out / "correction.json").read_text())
    assert spec["kind"] in ("structured-policy", "residual-policy") and spec["policy"] == "policy.pt2"
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["training"]["selected_step"] == 20 and "exported" not in evaluation["training"]


def test_the_laps_command_refuses_bad_grips_braking_and_a_run_without_laws_in_one_line(tmp_path, capsys):
    from analysis.tyre_laps_report import main

    (tmp_path / "laws").mkdir()
    for argv, expected in (
        ([str(tmp_path), "--grips", "0.5,abc"], "give numbers separated by commas"),
        ([str(tmp_path), "--grips", "0,0.5"], "--grips must lie in (0, 1.2]"),
        ([str(tmp_path), "--longitudinal", "0"], "--longitudinal must lie in (0, 1]"),
        ([str(tmp_path)], "no laws in"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--set", "bounds.speed=1e-300"], "bounds.speed = 1e-300 is below the episodes' starts (initial.V"),
        (["--set", "bounds.position=0.5"], "bounds.position = 0.5 is below the episodes' starts"),
        (["--policy", "planner", "--set", "bounds.speed=0.5"], "(task.start reaches 1)"),
    ],
)
def test_bounds_every_start_leaves_are_refused_before_anything_is_written(tmp_path, args, expected):
    """bounds.speed = 1e-300 ended every episode at its first step, exit 0 (issue #40, item 4)."""
    out = tmp_path / "log.mcap"
    code, _, err = invoke("lfbl-collect", ["bicycle", "--out", str(out), "--episodes", "2", *args])
    assert code == 2 and expected in err and "every episode would end at its first step" in err, err
    assert not out.exists()


def test_a_correction_without_its_fit_record_is_used_with_a_warning_that_it_cannot_be_checked(tmp_path):
    """A correction.json without fitted_for (an older file) was used without the plant and model
    check, silently (issue #40, item 5): it now says so, in one line, and still works."""
    import json

    code, _, err = invoke("lfbl-learn", ["lstsq", "--log", LOG, "--out", str(tmp_path / "fit")])
    assert code == 0, err
    spec = json.loads((tmp_path / "fit" / "correction.json").read_text())
    del spec["fitted_for"]
    old = tmp_path / "old" / "correction.json"
    old.parent.mkdir()
    old.write_text(json.dumps(spec))
    out = tmp_path / "drive.mcap"
    drive = ["bicycle", "--controller", str(old), "--episodes", "1", "--set", "steps=5", "--out", str(out)]
    done = run_cli("collectors.cli", *drive)
    assert done.returncode == 0 and out.is_file(), done.stderr
    (line,) = [w for w in done.stderr.splitlines() if "warning" in w]
    assert line.startswith("lfbl-collect: warning: the correction") and "records no fitted_for" in line
    assert "refit it" in line


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--preprocess", "net"], "the hold-random policy does not read preprocess"),
        (
            ["--set", "steer=random", "--set", "follow_gain=3"],
            "with steer = 'random' does not read follow_gain",
        ),
        (["--policy", "pursuit", "--set", "exploration=5"], "the pursuit policy does not read exploration"),
        (["--set", "pursuit_gain=0.3"], "(--policy pursuit)"),
        (["--episodes", "5", "--track-seeds", "1-3"], "give --episodes 3 or leave it out"),
    ],
)
def test_carracing_settings_its_policy_never_reads_are_refused(tmp_path, args, expected):
    """They were dropped without a word (issue #40, item 2); nothing is written."""
    out = tmp_path / "log.mcap"
    code, _, err = invoke("lfbl-collect", ["carracing", "--out", str(out), *args])
    assert code == 2 and expected in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize(
    "sets, expected",
    [
        (["model=linear", "hidden_units=[64,64]"], "hidden_units would change nothing (model = 'linear'"),
        (["model=linear", "hidden_units=[8]"], "hidden_units would change nothing"),
        (["gains=nominal", "gain_range=0.5"], "gain_range would change nothing (gains = 'nominal'"),
    ],
)
def test_direct_settings_its_model_never_reads_are_refused_even_at_their_default(tmp_path, sets, expected):
    out = tmp_path / "direct"
    argv = ["direct", "--log", LOG, "--out", str(out), *[a for s in sets for a in ("--set", s)]]
    code, _, err = invoke("lfbl-learn", argv)
    assert code == 2 and expected in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
