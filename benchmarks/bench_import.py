"""lfbl-import speed on 10,000 odometry samples (and 20,000 command samples), CSV and ROS 2 bag.

Baselines, in the same run on the same files: reading the source alone, the floor any importer pays
(polars.read_csv of the file; rosbags' AnyReader deserializing every message). The import's own work
(resampling, episodes, the state through the geometry, writing the log) is the difference.

    python benchmarks/bench_import.py [--seconds 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import polars as pl
from timing import best_of

from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.sources import typestore
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_bag, write_csv
from lfbl_data.config import load_config

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "import"


def read_bag(path: Path) -> None:
    from rosbags.highlevel import AnyReader

    with AnyReader([path], default_typestore=typestore()) as reader:
        for connection, _, data in reader.messages():
            reader.deserialize(data, connection.msgtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=200.0, help="drive length (50 Hz odometry)")
    args = parser.parse_args()
    config = dataclasses.replace(SyntheticDrive(), seconds=args.seconds)
    recorded = measurements(config, drive(config))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_csv(tmp / "drive.csv", recorded)
        write_bag(tmp / "bag", recorded)
        samples = len(recorded["odom"]["t"])
        for kind, source, map_name, baseline, label in (
            (
                "csv",
                tmp / "drive.csv",
                "racecar_csv.toml",
                lambda: pl.read_csv(tmp / "drive.csv"),
                "polars.read_csv",
            ),
            (
                "ros2",
                tmp / "bag",
                "ros2_odometry_ackermann.toml",
                lambda: read_bag(tmp / "bag"),
                "rosbags read",
            ),
        ):
            mapping = load_config(ImportMap, EXAMPLES / map_name)
            floor = best_of(3, baseline)
            out = tmp / f"{kind}.mcap"
            imported = best_of(
                3, lambda k=kind, s=source, m=mapping, o=out: import_recording(k, s, m, o, True)
            )
            print(
                f"{kind:>4}: {samples:,} odometry samples: {label} alone (baseline) {floor:.3f} s; "
                f"lfbl-import {imported:.3f} s ({imported / floor:.1f}× the baseline)"
            )


if __name__ == "__main__":
    main()
