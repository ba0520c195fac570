"""Tasks as data: task files, learners scored on them, reports replaying them."""

from __future__ import annotations

import json
import re
import shutil

import pytest

from collectors.collection.tasks import E1, load_task, load_tasks
from learners.lstsq import LstsqConfig
from learners.run_learner import run_lstsq
from lfbl_data.config import ConfigError
from tests.helpers import FIXTURES, ROOT

TASKS = ROOT / "tasks"


def test_the_shipped_e1_file_is_the_default_task():
    assert load_task(TASKS / "e1.toml") == E1


@pytest.mark.parametrize("path", sorted(TASKS.glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_task_loads_under_its_file_name(path):
    assert load_task(path).name == ("E1" if path.stem == "e1" else path.stem)


def test_a_task_is_named_by_its_file_unless_it_names_itself(tmp_path):
    (tmp_path / "my-stop.toml").write_text("steps = 100\n[task]\ngoal = [1.0, 2.0]\n")
    assert load_task(tmp_path / "my-stop.toml").name == "my-stop"
    assert load_task(TASKS / "stop-left.toml").name == "stop-left"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("steps = 1\n", "must be ≥ 2"),
        ("[task]\ngoal = [1.0]\n", "needs 2 values"),
        ("[task]\ngaol = [1.0, 2.0]\n", "unknown config key 'task.gaol'"),
        ("[task]\nwaypoints = [[10, 1.0]]\n", "waypoint is [step, p_x, p_y]"),
    ],
)
def test_a_bad_task_file_is_refused_naming_the_file_and_the_key(tmp_path, text, expected):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(ConfigError, match=re.escape(expected)) as refused:
        load_task(tmp_path / "bad.toml")
    assert str(refused.value).startswith(f"task file {tmp_path / 'bad.toml'}: ")


def test_two_tasks_of_one_name_are_refused(tmp_path):
    shutil.copy(TASKS / "slalom.toml", tmp_path / "copy.toml")
    with pytest.raises(ConfigError, match="two tasks are named 'slalom'"):
        load_tasks([TASKS / "slalom.toml", tmp_path / "copy.toml"])
    (tmp_path / "e1.toml").write_text((TASKS / "e1.toml").read_text().replace("5.0, 5.0", "6.0, 5.0"))
    with pytest.raises(ConfigError, match="'E1'"):  # another task under E1's name
        load_tasks([tmp_path / "e1.toml"])


def test_a_file_of_e1_itself_is_e1_and_a_file_without_a_task_is_refused(tmp_path):
    assert load_tasks([TASKS / "e1.toml"]) == ()  # E1 is always scored: the file adds nothing
    assert load_tasks([TASKS / "e1.toml", TASKS / "slalom.toml"])[0].name == "slalom"
    for text in ("", 'name = "mine"\nsteps = 300\n'):
        (tmp_path / "t.toml").write_text(text)
        with pytest.raises(ConfigError, match=r"has no \[task\] table"):
            load_tasks([tmp_path / "t.toml"])


def test_least_squares_is_scored_on_every_task_it_is_given(tmp_path):
    tasks = load_tasks([TASKS / "stop-left.toml", TASKS / "slalom.toml"])
    evaluation = run_lstsq(LstsqConfig(), FIXTURES / "bicycle_small.mcap", tmp_path / "l", True, tasks)
    assert set(evaluation["tasks"]) == {"stop-left", "slalom"}
    for name, t in evaluation["tasks"].items():
        assert t["nominal"]["return"] < 10 * t["oracle"]["return"] < 0, name  # the task shows the mismatch
        assert t["gap_closed_return"] > 0.99, name
    saved = json.loads((tmp_path / "l" / "evaluation.json").read_text())
    assert saved["tasks"]["slalom"]["learned"]["return"] == pytest.approx(
        evaluation["tasks"]["slalom"]["learned"]["return"]
    )


@pytest.mark.slow
def test_the_report_replays_the_tasks_it_is_given(tmp_path):
    from analysis.report import build_report

    run = tmp_path / "run"
    (run / "logs").mkdir(parents=True)
    shutil.copy(FIXTURES / "bicycle_small.mcap", run / "logs" / "train.mcap")
    run_lstsq(LstsqConfig(), run / "logs" / "train.mcap", run / "learn" / "lstsq", True)
    report = build_report(run, load_tasks([TASKS / "slalom.toml"]))
    metrics = json.loads((report.parent / "metrics.json").read_text())
    slalom = metrics["tasks"]["slalom"]
    assert set(slalom) == {"nominal", "oracle", "lstsq"}
    assert slalom["lstsq"]["gap_closed"]["planner"] > 0.99
    assert (report.parent / "task_slalom.png").stat().st_size > 10_000
    assert "## Task `slalom`" in report.read_text()
    assert (report.parent / "replays" / "slalom-lstsq-tracked.mcap").is_file()
