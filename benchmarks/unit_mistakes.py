"""Ten unit and frame mistakes in an import mapping (or its data), each on the synthetic drive and on
any IAC racecar CSV given (deep-dynamics' logs, read where they are): refused, warned or silent, with
the line the import printed.

    python benchmarks/unit_mistakes.py [PATH/LVMS_23_01_04_B.csv PATH/Putnam_park2023_run4_2.csv]

The mistakes: heading in deg/rad, positions in km, time in ms/s, velocities in km/h and in mph
declared m/s, x and y swapped, the steering's and the yaw rate's sign flipped, body velocities
mapped as world ones, the steering and the yaw rate each lagged by a second. "none" is the mapping
as written (routine warnings — the pedal map's fit, repaired glitches, a kept odd feature — are not
counted as findings).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
from lfbl_data.config import load_config
from lfbl_data.errors import LfblError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "import"
ROUTINE = ("pedal map explains", "glitches", "one-sample spikes", "kept (the learners")
SYNTHETIC = {"heading": "deg", "time": "ms", "x": "x", "y": "y", "t": "time_ms", "steer": "steer_deg"}
SYNTHETIC |= {"yaw": "yaw_rate_dps", "vel": ("vx", "vy"), "map": EXAMPLES / "racecar_csv.toml"}
IAC = {"heading": "rad", "time": "s", "x": "x(m)", "y": "y(m)", "t": "# time(s)", "steer": "delta(rad)"}
IAC |= {"yaw": "omega(rad/s)", "vel": ("vx(m/s)", "vy(m/s)"), "map": EXAMPLES / "iac_dallara_csv.toml"}


def _shift(frame: pl.DataFrame, k: dict, column: str) -> pl.DataFrame:
    """``column`` one second later (rows at the time column's median spacing)."""
    spacing = float(np.nanmedian(np.diff(frame[k["t"]].drop_nulls().to_numpy())))
    seconds = spacing * (1e-3 if k["time"] == "ms" else 1.0)
    return frame.with_columns(pl.col(column).shift(round(1.0 / seconds)))


def mistakes(k: dict) -> dict[str, tuple[list[str], object]]:
    """Each mistake as (--set overrides of the mapping, an edit of the data or None)."""
    other_heading, other_time = (
        ("rad" if k["heading"] == "deg" else "deg"),
        ("s" if k["time"] == "ms" else "ms"),
    )
    scaled = lambda factor: lambda f: f.with_columns([pl.col(c) * factor for c in k["vel"]])  # noqa: E731
    return {
        "none": ([], None),
        "heading deg/rad": ([f'signals.heading.unit="{other_heading}"'], None),
        "positions in km": (['signals.position_x.unit="km"', 'signals.position_y.unit="km"'], None),
        "time ms/s": ([f'time.unit="{other_time}"'], None),
        "velocities km/h as m/s": ([], scaled(3.6)),
        "velocities mph as m/s": ([], scaled(1 / 0.44704)),
        "x and y swapped": ([f'signals.position_x.field="{k["y"]}"', f'signals.position_y.field="{k["x"]}"'],
                            None),
        "steering sign flipped": (["signals.steering.scale=-1.0"], None),
        "yaw-rate sign flipped": (["signals.yaw_rate.scale=-1.0"], None),
        "body velocities as world": (['signals.velocity_frame="world"'], None),
        "steering lagged 1 s": ([], lambda f: _shift(f, k, k["steer"])),
        "yaw rate lagged 1 s": ([], lambda f: _shift(f, k, k["yaw"])),
    }  # fmt: skip


def outcome(source: Path, mapping: ImportMap, out: Path) -> str:
    try:
        summary = import_recording("csv", source, mapping, out, overwrite=True)
    except LfblError as err:
        return f"refused: {err}"
    found = [w for w in summary["warnings"] if not any(r in w for r in ROUTINE)]
    return "warned: " + " | ".join(found) if found else "silent"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("iac", nargs="*", type=Path, help="IAC racecar CSVs (deep-dynamics' data)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        config = SyntheticDrive()
        write_csv(folder / "synthetic.csv", measurements(config, drive(config)))
        sources = {"synthetic": (folder / "synthetic.csv", SYNTHETIC)} | {p.stem: (p, IAC) for p in args.iac}
        caught = total = 0
        for name, (path, k) in sources.items():
            frame = pl.read_csv(path)
            for mistake, (overrides, edit) in mistakes(k).items():
                source = path
                if edit is not None:
                    source = folder / f"{name}-edited.csv"
                    edit(frame).write_csv(source)
                line = outcome(source, load_config(ImportMap, k["map"], overrides), folder / "out.mcap")
                if mistake != "none":
                    total += 1
                    caught += not line.startswith("silent")
                print(f"{name[:12]:12s} {mistake:25s} {line[:170]}")
    print(f"caught {caught} of {total} mistakes")


if __name__ == "__main__":
    main()
