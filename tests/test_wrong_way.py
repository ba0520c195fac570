"""Messages that sent the user the wrong way (issue #40, item 6): each case now gets one line that
names the real problem and its fix, exit 2, and no file written."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from collectors.recorded.align import GAP_S
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
from lfbl_data import read_log
from tests.helpers import FIXTURES, ROOT
from tests.test_bad_inputs import invoke as invoke_lfbl
from tests.test_recorded import CSV_MAP
from tests.test_recorded import invoke as invoke_import

DRIVE = SyntheticDrive(seconds=90.0)


@pytest.fixture(scope="module")
def drive_csv(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("wrong_way")
    write_csv(d / "drive.csv", measurements(DRIVE, drive(DRIVE)))
    (d / "dangling.mcap").symlink_to(d / "nowhere" / "x.mcap")
    (d / "loop_a").symlink_to(d / "loop_b")
    (d / "loop_b").symlink_to(d / "loop_a")
    code, err = invoke_import(
        ["csv", str(d / "drive.csv"), "--map", str(CSV_MAP), "--out", str(d / "imported.mcap")]
    )
    assert code == 0, err
    return d


def _edit_csv(d: Path, out: Path, edit) -> Path:
    edit(pl.read_csv(d / "drive.csv")).write_csv(out)
    return out


def _map(tmp_path: Path, old: str, new: str) -> Path:
    text = CSV_MAP.read_text()
    assert old in text
    (tmp_path / "map.toml").write_text(text.replace(old, new, 1))
    return tmp_path / "map.toml"


def _import_refused(source: Path, mapping: Path, out: Path, says: str) -> None:
    code, err = invoke_import(["csv", str(source), "--map", str(mapping), "--out", str(out)])
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err, err
    assert not out.exists() and not Path(f"{out}.part").exists()


@pytest.mark.parametrize(
    ("factor", "unit", "says"),
    [
        (1.0, "s", "set time.unit = 'ms'"),
        (1e6, "ms", "set time.unit = 'ns'"),
        (1e-3, "ms", "set time.unit = 's'"),
    ],
    ids=["ms as s", "ns as ms", "s as ms"],
)
def test_a_time_column_in_another_unit_is_named_by_its_spacing(factor, unit, says, drive_csv, tmp_path):
    """ms read as s said "no episode … raise align.max_staleness" (ns: a numpy warning, then 'time.field')."""
    source = _edit_csv(drive_csv, tmp_path / "t.csv", lambda f: f.with_columns(pl.col("time_ms") * factor))
    mapping = _map(tmp_path, 'unit = "ms"', f'unit = "{unit}"')
    _import_refused(source, mapping, tmp_path / "o.mcap", says)


def test_a_grid_rate_below_one_hertz_is_refused_naming_align_rate(drive_csv, tmp_path):
    """align.rate = 0.001 blamed time.unit."""
    mapping = _map(tmp_path, "rate = 50.0", "rate = 0.001")
    _import_refused(drive_csv / "drive.csv", mapping, tmp_path / "o.mcap", "'align.rate' must be ≥ 1")


def test_a_row_with_more_fields_than_the_header_is_named_by_its_line(drive_csv, tmp_path):
    """polars said "found more fields than defined in 'Schema'"."""
    lines = (drive_csv / "drive.csv").read_text().splitlines()
    lines.insert(40, lines[40] + ",1,2")
    (tmp_path / "ragged.csv").write_text("\n".join(lines) + "\n")
    _import_refused(
        tmp_path / "ragged.csv", CSV_MAP, tmp_path / "o.mcap", "line 41 holds 13 fields, the header 11"
    )


def test_carriage_return_line_ends_and_a_byte_order_mark_import_as_the_plain_file(drive_csv, tmp_path):
    """CR line ends listed data values as column names; a BOM in the mapping read as "Invalid statement"."""
    text = (drive_csv / "drive.csv").read_bytes()
    (tmp_path / "cr.csv").write_bytes(text.replace(b"\n", b"\r"))
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + CSV_MAP.read_bytes())
    for source, mapping in ((drive_csv / "drive.csv", CSV_MAP), (tmp_path / "cr.csv", tmp_path / "bom.toml")):
        out = tmp_path / f"{source.stem}.mcap"
        code, err = invoke_import(["csv", str(source), "--map", str(mapping), "--out", str(out)])
        assert code == 0, err
    a, b = (read_log(tmp_path / f"{n}.mcap").steps for n in ("drive", "cr"))
    assert a.height == b.height > 1000 and a.drop("episode").equals(b.drop("episode"))


def test_impossible_speeds_are_refused_and_a_few_glitches_dropped_with_a_warning(drive_csv, tmp_path):
    """Speeds near 1e300 ended in a LinAlgError in the pedal fit."""
    huge = _edit_csv(drive_csv, tmp_path / "huge.csv", lambda f: f.with_columns(pl.col("vx") * 1e300))
    _import_refused(huge, CSV_MAP, tmp_path / "o.mcap", "signals.velocity_x reaches")
    vx = pl.read_csv(drive_csv / "drive.csv")["vx"].to_numpy().copy()
    vx[np.flatnonzero(np.isfinite(vx))[200:203]] = 1e300
    glitch = _edit_csv(drive_csv, tmp_path / "glitch.csv", lambda f: f.with_columns(pl.Series("vx", vx)))
    code, err = invoke_import(["csv", str(glitch), "--map", str(CSV_MAP), "--out", str(tmp_path / "g.mcap")])
    assert code == 0 and "signals.velocity_x: dropped 3 sample(s)" in err, err


def test_two_recordings_months_apart_are_two_sets_of_episodes_not_one_huge_grid(drive_csv, tmp_path):
    """LVMS and Putnam in one CSV, 223 days apart: the grid spanned the gap (killed at 21.8 GB)."""
    first = pl.read_csv(drive_csv / "drive.csv")
    later = first.with_columns(pl.col("time_ms") + 223 * 86400e3)
    pl.concat([first, later]).write_csv(tmp_path / "two.csv")
    code, err = invoke_import(
        ["csv", str(tmp_path / "two.csv"), "--map", str(CSV_MAP), "--out", str(tmp_path / "t.mcap")]
    )
    assert (
        code == 0 and f"gap(s) where a signal has no sample for over {GAP_S:g} s" in err and "223 days" in err
    ), err
    code, _ = invoke_import(
        ["csv", str(drive_csv / "drive.csv"), "--map", str(CSV_MAP), "--out", str(tmp_path / "o.mcap")]
    )
    one, two = read_log(tmp_path / "o.mcap"), read_log(tmp_path / "t.mcap")
    assert (
        two.steps["episode"].n_unique() == 2 * one.steps["episode"].n_unique()
        and abs(two.steps.height - 2 * one.steps.height) <= 2
    )


def test_pedals_that_never_move_say_what_to_map_instead(drive_csv, tmp_path):
    flat = _edit_csv(
        drive_csv,
        tmp_path / "flat.csv",
        lambda f: f.with_columns(pl.col("throttle_pct") * 0 + 5, pl.col("brake") * 0),
    )
    mapping = _map(
        tmp_path,
        'accel = { field = "accel", unit = "m/s^2" }',
        'throttle = { field = "throttle_pct", unit = "%" }\nbrake = { field = "brake", unit = "kPa" }',
    )
    _import_refused(
        flat, mapping, tmp_path / "o.mcap", "map a commanded or measured acceleration as signals.accel"
    )


CASES = [
    ("receding with a reference weight", "lfbl-collect",
     ["bicycle", "--out", "o.mcap", "--policy", "receding", "--set", "planner.reference_weight=5"],
     "set it there as stack.reference_weight"),
    ("a whole number past 2^53", "lfbl-collect",
     ["bicycle", "--out", "o.mcap", "--set", "pose_every=99999999999999999999"],
     "'pose_every' is out of range"),
    ("an empty --log", "lfbl-learn", ["lstsq", "--log", "", "--out", "l"], "argument --log: is empty"),
    ("an empty run folder", "lfbl-report", [""], "is empty: give a file or folder name"),
    ("--out a dangling link", "lfbl-collect", ["bicycle", "--out", "{in}/dangling.mcap", "--episodes", "2"],
     "is a symbolic link to"),
    ("sac offline with an online setting", "lfbl-learn",
     ["sac", "--log", "{log}", "--out", "s", "--set", "buffer_size=5"],
     "buffer_size: read only with mode = 'online'"),
    ("sac online with relabel", "lfbl-learn",
     ["sac", "--log", "{log}", "--out", "s", "--mode", "online", "--set", "problem.relabel=0.5"],
     "problem.relabel: read only with mode = 'offline'"),
    ("sac residual with structured_scale", "lfbl-learn",
     ["sac", "--log", "{log}", "--out", "s", "--set", "problem.structured_scale=2"],
     "read only with problem.framing = 'structured'"),
    ("a task on a recorded car", "lfbl-learn",
     ["lstsq", "--log", "{in}/imported.mcap", "--out", "l", "--task", str(ROOT / "tasks" / "slalom.toml")],
     "this log's plant is recorded, which no learner can replay: drop --task"),
    ("--out a loop of links", "lfbl-learn",
     ["lstsq", "--log", str(FIXTURES / "bicycle_small.mcap"), "--out", "{in}/loop_a"],
     "which does not exist (or loops back)"),
]  # fmt: skip


@pytest.mark.parametrize(("name", "prog", "argv", "says"), CASES, ids=[c[0] for c in CASES])
def test_a_message_names_the_real_problem(name, prog, argv, says, drive_csv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    log = str(FIXTURES / "bicycle_small.mcap")
    code, _, err = invoke_lfbl(prog, [a.replace("{in}", str(drive_csv)).replace("{log}", log) for a in argv])
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err, f"{name}: {err}"
    assert list(tmp_path.iterdir()) == [], name
    assert not (drive_csv / "dangling.mcap.part").exists()


def test_a_sweep_grid_of_a_hundred_million_trials_is_refused_before_it_is_built(tmp_path, monkeypatch):
    grid = "\n".join(f"p{i} = [{', '.join(str(j) for j in range(10))}]" for i in range(8))
    (tmp_path / "big.toml").write_text(f'learner = "lstsq"\nlog = "log.mcap"\n[grid]\n{grid}\n')
    code, _, err = invoke_lfbl(
        "lfbl-learn", ["sweep", "--config", str(tmp_path / "big.toml"), "--out", str(tmp_path / "s")]
    )
    assert code == 2 and "asks for 100,000,000 trials" in err and "narrow the grid" in err, err


def test_a_deleted_working_folder_is_one_line_not_a_library_abort(tmp_path):
    """torch's libraries aborted with "Intel oneMKL FATAL ERROR" in a deleted folder."""
    gone = tmp_path / "gone"
    gone.mkdir()
    script = f"import os; os.chdir({str(gone)!r}); os.rmdir({str(gone)!r}); import learners.cli"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 2 and "the current folder no longer exists" in run.stderr, run.stderr
    assert "FATAL" not in run.stderr


def test_a_feature_mapped_to_the_time_column_is_refused_and_a_merely_odd_one_kept(drive_csv, tmp_path):
    """roll mapped to the time column was learned from at 1.67e9 rad; a public log's roll spans ±2.3 rad."""
    accel = 'accel = { field = "accel", unit = "m/s^2" }'
    mapping = _map(tmp_path, accel, f'{accel}\nroll = {{ field = "time_ms", unit = "rad" }}')
    _import_refused(drive_csv / "drive.csv", mapping, tmp_path / "o.mcap", "signals.roll reaches 9e+04 rad")
    odd = _edit_csv(
        drive_csv, tmp_path / "odd.csv", lambda f: f.with_columns((pl.col("yaw_deg") * 0 + 2.0).alias("r"))
    )
    mapping = _map(tmp_path, accel, f'{accel}\nroll = {{ field = "r", unit = "rad" }}')
    code, err = invoke_import(["csv", str(odd), "--map", str(mapping), "--out", str(tmp_path / "k.mcap")])
    assert code == 0 and "kept (the learners read it as a feature only)" in err, err


@pytest.mark.parametrize(
    ("kind", "mapping", "says"),
    [("ros2", CSV_MAP, "time.field, time.unit: read from a CSV only"),
     ("csv", CSV_MAP.with_name("ros2_odometry_ackermann.toml"), "signals.position_x.topic")],
    ids=["a bag with a CSV's keys", "a CSV with a bag's topics"],
)  # fmt: skip
def test_keys_of_the_other_kind_of_source_are_refused(kind, mapping, says, drive_csv, tmp_path):
    code, err = invoke_import(
        [kind, str(drive_csv / "drive.csv"), "--map", str(mapping), "--out", str(tmp_path / "o.mcap")]
    )
    assert code == 2 and says in err and "drop them" in err, err


def test_x_and_y_swapped_are_named_and_a_lagged_steering_column_is_warned_about(drive_csv, tmp_path):
    """Two of the issue's ten mistakes no unit explains (the others: tests/test_recorded.py)."""
    swapped = _map(tmp_path, 'position_x = { field = "x"', 'position_x = { field = "y"')
    swapped.write_text(
        swapped.read_text().replace('position_y = { field = "y"', 'position_y = { field = "x"')
    )
    _import_refused(
        drive_csv / "drive.csv", swapped, tmp_path / "o.mcap", "swap the fields of signals.position_x"
    )
    late = _edit_csv(
        drive_csv, tmp_path / "late.csv", lambda f: f.with_columns(pl.col("steer_deg").shift(100))
    )
    code, err = invoke_import(["csv", str(late), "--map", str(CSV_MAP), "--out", str(tmp_path / "late.mcap")])
    assert code == 0 and "signals.steering matches the yaw rate best 1.00 s after it" in err, err


def test_an_acceleration_of_the_wrong_sign_is_refused_and_a_steering_100_times_small_warned(
    drive_csv, tmp_path
):
    """Found by benchmarks/bad_input_campaign.py: both imported without a word."""
    flipped = _map(
        tmp_path,
        'accel = { field = "accel", unit = "m/s^2" }',
        'accel = { field = "accel", unit = "m/s^2", scale = -1.0 }',
    )
    _import_refused(drive_csv / "drive.csv", flipped, tmp_path / "o.mcap", "set signals.accel.scale = -1")
    small = _map(tmp_path, 'unit = "deg" }\naccel', 'unit = "deg", scale = 0.01 }\naccel')
    code, err = invoke_import(
        ["csv", str(drive_csv / "drive.csv"), "--map", str(small), "--out", str(tmp_path / "s.mcap")]
    )
    assert code == 0 and "as fast as signals.steering says through the geometry" in err, err


def test_a_header_row_repeated_inside_a_csv_is_named(drive_csv, tmp_path):
    lines = (drive_csv / "drive.csv").read_text().splitlines()
    (tmp_path / "joined.csv").write_text("\n".join([*lines[:300], lines[0], *lines[300:]]) + "\n")
    _import_refused(
        tmp_path / "joined.csv", CSV_MAP, tmp_path / "o.mcap", "the header row comes again inside the file"
    )
