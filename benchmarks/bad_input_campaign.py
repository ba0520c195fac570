"""A bad-input campaign: hundreds of mistakes a user makes, each run through a command's real ``main``.

Drawn from families, not from the cases the tests hold: an import mapping with one key changed (each
signal's unit to another of its kind, its scale, its offset, its field to another column; the time,
grid, episode and vehicle settings out of their sense), a CSV with its contents damaged (cells, rows,
columns, the header, the clock), and ``--set`` values of the wrong type, size or name for
``lfbl-collect``, ``lfbl-learn`` and ``lfbl-import``. Every input is a mistake, so each outcome is
sorted as:

- **traceback**: anything but exit 0 or a one-line ``prog: error: ...`` with exit 2;
- **refused**: exit 2 in one line (printed with ``--show refused`` to read whether it names the fix);
- **warned**: exit 0 with a ``warning:`` line;
- **silent**: exit 0 and no warning — listed for a person to judge: harmless, or silently wrong.

    python benchmarks/bad_input_campaign.py [--seed 0] [--show silent|refused|warned]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl

from analysis.cli import main as report_main
from collectors.cli import main as collect_main
from collectors.recorded.cli import main as import_main
from collectors.recorded.mapping import KIND, UNITS
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_bag, write_csv
from learners.cli import main as learn_main

ROOT = Path(__file__).resolve().parents[1]
CSV_MAP = ROOT / "examples" / "import" / "racecar_csv.toml"
LOG = ROOT / "tests" / "fixtures" / "bicycle_small.mcap"
MAINS: dict[str, Callable[[list[str]], int]] = {
    "lfbl-collect": collect_main,
    "lfbl-learn": learn_main,
    "lfbl-import": import_main,
    "lfbl-report": report_main,
}
MAPPED = {  # the racecar mapping's signals and their CSV columns
    "position_x": "x",
    "position_y": "y",
    "heading": "yaw_deg",
    "velocity_x": "vx",
    "velocity_y": "vy",
    "yaw_rate": "yaw_rate_dps",
    "steering": "steer_deg",
    "accel": "accel",
}


def run(prog: str, argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            code = MAINS[prog](argv)
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else 1
        except BaseException as exc:  # what the campaign counts as a traceback
            return -1, f"{type(exc).__name__}: {exc}"
    return code, err.getvalue()


def verdict(code: int, err: str) -> str:
    lines = [line for line in err.strip().splitlines() if "%|" not in line and line.strip()]
    if code == 2 and len(lines) == 1 and ": error: " in lines[0] and "Traceback" not in err:
        return "refused"
    if code == 0 and "Traceback" not in err:
        return "warned" if any(": warning: " in line for line in lines) else "silent"
    return "traceback"


def mapping_cases() -> list[tuple[str, list[str]]]:
    """(name, --set overrides of the racecar mapping): one changed key each."""
    cases = []
    for name, column in MAPPED.items():
        declared = {"heading": "deg", "yaw_rate": "deg/s", "steering": "deg"}.get(name)
        declared = declared or {"length": "m", "speed": "m/s", "acceleration": "m/s^2"}[KIND[name]]
        for unit in UNITS[KIND[name]]:
            if unit not in (declared, "quaternion", "µs"):
                cases.append((f"{name} in {unit}", [f'signals.{name}.unit="{unit}"']))
        for scale in (-1.0, 10.0, 0.01, 1e5):
            cases.append((f"{name} × {scale:g}", [f"signals.{name}.scale={scale}"]))
        cases.append((f"{name} offset 1e4", [f"signals.{name}.offset=10000.0"]))
        for other in ("time_ms", "brake", "throttle_pct"):
            cases.append((f"{name} mapped to {other}", [f'signals.{name}.field="{other}"']))
        if column != "x":
            cases.append((f"{name} mapped to x", [f'signals.{name}.field="x"']))
    for key, values in {
        "time.unit": ['"us"', '"ns"', '"s"', '"datetime"', '"minutes"'],
        "align.rate": ["0.5", "2000.0", "1e-9", "-50.0"],
        "align.max_staleness": ["1e-9", "1e5", "0.0"],
        "align.smooth": ["4", "3", "999999"],
        "episodes.min_speed": ["-1.0", "1e9"],
        "episodes.min_duration": ["0.0", "1e6"],
        "episodes.max_duration": ["0.5", "-3.0"],
        "vehicle.l_r": ["0.0", "-1.0", "1000.0", "0.001"],
        "vehicle.l_f": ["-1.0", "1000.0"],
        "vehicle.sensor_x": ["50.0", "-7.0"],
        "outliers.threshold": ["0.0", "1e-9"],
        "beta": ['"slip"'],
        "csv.separator": ['";"', '""', '",,"'],
        "time.field": ['"vx"', '""', '"nope"'],
        "speed_floor": ["-1.0", "1e9"],
    }.items():
        cases += [(f"{key} = {v}", [f"{key}={v}"]) for v in values]
    return cases


ROS_MAP = ROOT / "examples" / "import" / "ros2_odometry_ackermann.toml"
ROS_FIELDS = {
    "position_x": "pose.pose.position.x",
    "heading": "pose.pose.orientation",
    "velocity_x": "twist.twist.linear.x",
    "yaw_rate": "twist.twist.angular.z",
    "steering": "drive.steering_angle",
    "accel": "drive.acceleration",
}


def bag_cases() -> list[tuple[str, list[str]]]:
    """(name, --set overrides of the bag mapping): a topic, a field or a unit wrong."""
    cases = []
    for name, field in ROS_FIELDS.items():
        topic = "/drive" if name in ("steering", "accel") else "/odom"
        other = "/odom" if topic == "/drive" else "/drive"
        cases += [
            (f"{name} on topic {other}", [f'signals.{name}.topic="{other}"']),
            (f"{name} on a missing topic", [f'signals.{name}.topic="/nope"']),
            (f"{name} on no topic", [f'signals.{name}.topic=""']),
            (f"{name} field misspelt", [f'signals.{name}.field="{field}s"']),
            (f"{name} field a message", [f'signals.{name}.field="{field.rsplit(".", 1)[0]}"']),
            (f"{name} field the header", [f'signals.{name}.field="header.stamp.sec"']),
            (f"{name} × 100", [f"signals.{name}.scale=100.0"]),
        ]
    cases += [
        ("heading as rad", ['signals.heading.unit="rad"']),
        ("stamps as received", ['time.stamp="receive"']),
        ("time stamp unknown", ['time.stamp="gps"']),
        ("a CSV's time column", ['time.field="stamp"']),
    ]
    return cases


def report_cases(folder: Path) -> list[tuple[str, str, list[str]]]:
    """lfbl-report and lfbl-learn choose / ensemble given the wrong things."""
    (folder / "notes.txt").write_text("hello\n")
    (folder / "empty_run").mkdir()
    (folder / "fake.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 100)
    wrong = [str(folder / "notes.txt"), str(folder / "empty_run"), str(folder / "fake.mcap"), str(folder)]
    cases = [(f"report {Path(w).name}", "lfbl-report", [w]) for w in wrong]
    cases += [(f"report --task {Path(w).name}", "lfbl-report", [str(LOG), "--task", w]) for w in wrong]
    cases += [
        (f"choose among {Path(w).name}", "lfbl-learn", ["choose", "--log", str(LOG), "--candidates", w])
        for w in wrong
    ]
    cases += [
        (
            f"ensemble of {Path(w).name}",
            "lfbl-learn",
            ["ensemble", "--members", w, w, "--log", str(LOG), "--out", "{o}/e"],
        )
        for w in wrong
    ]
    cases += [
        (f"choose on log {Path(w).name}", "lfbl-learn", ["choose", "--log", w, "--candidates", str(folder)])
        for w in wrong
    ]
    return cases


def csv_edits(rng: np.random.Generator) -> dict[str, Callable[[pl.DataFrame], pl.DataFrame | bytes]]:
    """Ways a CSV's contents go wrong (each returns the damaged frame, or the file's bytes)."""

    def text_cells(f):
        v = f["vx"].cast(pl.String).to_list()
        for i in rng.choice(len(v), 40, replace=False):
            v[i] = "ERR"
        return f.with_columns(pl.Series("vx", v))

    def header_again(f):
        head, rest = f.head(500).write_csv().encode(), f.slice(500).write_csv(include_header=False).encode()
        return head + ",".join(f.columns).encode() + b"\n" + rest

    later_half, every_50th = pl.int_range(pl.len()) > pl.len() // 2, pl.int_range(pl.len()) % 50 == 0
    return {
        "time runs backwards": lambda f: f.with_columns(-pl.col("time_ms")),
        "time restarts half way": lambda f: f.with_columns(
            pl.when(later_half).then(pl.col("time_ms") - 60_000).otherwise(pl.col("time_ms"))
        ),
        "rows shuffled": lambda f: f.sample(fraction=1.0, shuffle=True, seed=int(rng.integers(1 << 30))),
        "every row twice": lambda f: pl.concat([f, f]),
        "text cells in a number column": text_cells,
        "header only": lambda f: f.head(0),
        "three rows": lambda f: f.head(3),
        "one column": lambda f: f.select("time_ms"),
        "column names upper case": lambda f: f.rename({c: c.upper() for c in f.columns}),
        "header repeated inside": header_again,
        "latin-1 byte in the header": lambda f: b"\xe9" + f.write_csv().encode(),
        "semicolons": lambda f: f.write_csv(separator=";").encode(),
        "decimal commas": lambda f: f.write_csv(separator=";").replace(".", ",").encode(),
        "cut mid-line": lambda f: f.write_csv().encode()[: -37],
        "positions frozen": lambda f: f.with_columns(pl.col("x") * 0, pl.col("y") * 0),
        "velocities zero": lambda f: f.with_columns(pl.col("vx") * 0, pl.col("vy") * 0),
        "heading wrapped to ±180°": lambda f: f.with_columns(((pl.col("yaw_deg") + 180) % 360) - 180),
        "inf cells": lambda f: f.with_columns(vx=pl.when(every_50th).then(float("inf")).otherwise("vx")),
        "a 10 s dropout of everything": lambda f: f.filter(~pl.col("time_ms").is_between(30_000, 40_000)),
        "time in seconds mapped as ms": lambda f: f.with_columns(pl.col("time_ms") / 1000),
        "steering in radians mapped as degrees": lambda f: f.with_columns(pl.col("steer_deg") * np.pi / 180),
        "accel in g": lambda f: f.with_columns(pl.col("accel") / 9.81),
        "x and y in mm": lambda f: f.with_columns(pl.col("x") * 1000, pl.col("y") * 1000),
        "empty file": lambda f: b"",
        "only a BOM": lambda f: b"\xef\xbb\xbf",
        "null bytes": lambda f: f.write_csv().encode().replace(b"\n", b"\x00\n", 5),
    }  # fmt: skip


SET_CASES = [
    ("lfbl-collect", ["bicycle", "--out", "{o}/c.mcap", "--episodes", "2"], bad)
    for bad in [
        "dt=1e-12", "dt=5.0", "steps=1", "steps=99999999999", "plant.l_r=1e-12", "plant.l_f=1e6",
        "plant.accel_gain=-1.0", "controller.speed_floor=-1.0", "exploration.input_noise=[1,0]",
        "exploration.input_noise=[0,1e9]", "initial.V=[-5,-1]", "initial.V=[1e6,1e7]", "policy=\"random \"",
        "policy=7", "seed=-1", "batch=1e3", "task.goal=[1,2]", "task.replan_every=0", "bounds.speed=0",
        "pose_every=-3", "plant=3", "controller=[1]", "exploration.v_max=nan", "initial=1",
    ]
] + [
    ("lfbl-learn", ["lstsq", "--log", str(LOG), "--out", "{o}/l"], bad)
    for bad in ["holdout=0", "holdout=1", "holdout=0.999", "ridge=-1", "ridge=1e300", "split_seed=-1",
                "features=[\"V\",\"V\"]", "features=[\"warp\"]", "features=[]", "seed=1.5", "target=\"x\""]
] + [
    ("lfbl-learn", ["sac", "--log", str(LOG), "--out", "{o}/s", "--steps", "5"], bad)
    for bad in ["batch_size=0", "gamma=1", "gamma=-0.1", "hidden_units=[]", "hidden_units=[0]",
                "actor_learning_rate=0", "eval_every=0", "holdout=2", "validation=1", "select=\"worst\"",
                "problem.reward_scale=0", "problem.features=[\"V\",\"warp\"]", "device=\"tpu\"",
                "initial_temperature=-1", "problem.residual_scale=[1,2,3]"]
] + [
    ("lfbl-learn", ["direct", "--log", str(LOG), "--out", "{o}/d", "--quiet"], bad)
    for bad in ["max_epochs=0", "lr=0", "lr=10", "hidden_units=[1000000]", "batch_size=0",
                "patience=-1", "model=\"cubic\"", "gain_range=-1", "inputs=[\"nope\"]", "holdout=0"]
] + [
    ("lfbl-collect", ["carracing", "--out", "{o}/r.mcap", "--episodes", "1", "--set", "steps=20"], bad)
    for bad in ['policy="stack"', "hold_steps=0", "correction_weight=2", "exploration=5", "input_noise=[1]",
                "pedal_holds=1.5", "track_seeds=[-1]", "stack.horizon=1", "stack.line=\"straight\"",
                "stack.v_norm=\"1\"", "stack.accel_limit=[[0,1],[0,2]]", "stack.accel_limit=[]",
                "stack.controller.beta_max=2", "stack.spin_slip=-1", "stack.tracker.input_weight=0",
                'preprocess="nowhere.pt2"', 'correction="nowhere.json"', "stack.fastest.step=0"]
]  # fmt: skip
"""(command, arguments, one bad --set value)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--show", choices=["silent", "refused", "warned", "traceback"], action="append", default=[]
    )
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    counts, shown = collections.Counter(), collections.defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        config = SyntheticDrive(seconds=90.0, seed=args.seed)
        write_csv(folder / "drive.csv", measurements(config, drive(config)))
        cases = []
        for name, overrides in mapping_cases():
            argv = ["csv", str(folder / "drive.csv"), "--map", str(CSV_MAP), "--out", "{o}/i.mcap"]
            cases.append(
                (f"mapping: {name}", "lfbl-import", [*argv, *(a for o in overrides for a in ("--set", o))])
            )
        write_bag(folder / "drive_bag", measurements(config, drive(config)))
        for name, overrides in bag_cases():
            argv = ["ros2", str(folder / "drive_bag"), "--map", str(ROS_MAP), "--out", "{o}/b.mcap"]
            cases.append(
                (
                    f"bag mapping: {name}",
                    "lfbl-import",
                    [*argv, *(a for o in overrides for a in ("--set", o))],
                )
            )
        cases += [(f"{name}", prog, argv) for name, prog, argv in report_cases(folder)]
        frame = pl.read_csv(folder / "drive.csv")
        for name, edit in csv_edits(rng).items():
            damaged = edit(frame)
            path = folder / f"{len(cases):04d}.csv"
            path.write_bytes(damaged) if isinstance(damaged, bytes) else damaged.write_csv(path)
            cases.append(
                (
                    f"csv: {name}",
                    "lfbl-import",
                    ["csv", str(path), "--map", str(CSV_MAP), "--out", "{o}/i.mcap"],
                )
            )
        for prog, argv, bad in SET_CASES:
            cases.append((f"{prog} {argv[0]}: --set {bad}", prog, [*argv, "--set", bad]))
        for i, (name, prog, argv) in enumerate(cases):
            out = folder / f"out{i:04d}"
            out.mkdir()
            code, err = run(prog, [a.replace("{o}", str(out)) for a in argv])
            kind = verdict(code, err)
            counts[kind] += 1
            shown[kind].append(f"{name}: exit {code}: {' | '.join(err.strip().splitlines()[-3:])[:300]}")
    print(
        f"{len(cases)} bad inputs: "
        + ", ".join(f"{counts[k]} {k}" for k in ("refused", "warned", "silent", "traceback"))
    )
    for kind in ["traceback", *args.show]:
        for line in shown[kind]:
            print(f"  [{kind}] {line}")


if __name__ == "__main__":
    main()
