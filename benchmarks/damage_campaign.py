"""A damage campaign: small logs of five kinds (a random, a planned, a CarRacing and an imported log
of format 3, the test fixture of format 2), cut, flipped and opcode-changed, each read by lfbl and
(with ``--mcap-core``) by ``@mcap/core``, the TypeScript MCAP reader the Foxglove app is built on.
Every damaged file is also recovered (``lfbl-collect recover``) and the recovered file read again; an
imported log's raw topics are also mapped again (``lfbl-import log``), which must refuse in one line,
warn, or give the undamaged log's raw values.

It prints, over all files: tracebacks (any error but lfbl's one-line refusal), changed rows (a row
read that differs from the undamaged log's), files lfbl reads without a warning while @mcap/core
(indexed, as Foxglove opens a file with a summary, or streamed with CRCs checked) loses or refuses
messages, and recovered files that @mcap/core does not read completely.

    npm install --prefix /tmp/mcapjs @mcap/core@2.2.2 @mcap/support@1.1.0 @mcap/nodejs@1.0.2
    python benchmarks/damage_campaign.py --files 2000 --mcap-core /tmp/mcapjs [--seed 0]
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import struct
import subprocess
import tempfile
import warnings
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
from collectors.recorded.import_log import import_recording
from collectors.recorded.mapping import ImportMap
from collectors.recorded.sources import read_source
from collectors.recorded.synthetic import SyntheticDrive, drive, measurements, write_csv
from lfbl_data import LogFormatError, read_log, recover
from lfbl_data.config import load_config
from lfbl_data.errors import LfblError
from lfbl_data.scan import MAGIC

OPCODES = list(range(0x01, 0x11))
ROOT = Path(__file__).resolve().parents[1]
FORMAT_2 = ROOT / "tests" / "fixtures" / "bicycle_small_format2.mcap"
CSV_MAP = load_config(ImportMap, ROOT / "examples" / "import" / "racecar_csv.toml")


def logs(folder: Path) -> dict[str, Path]:
    bicycle = load_config(BicycleCollectConfig, overrides=["episodes=3", "steps=8"])
    planned = load_config(BicycleCollectConfig, overrides=['policy="planner"', "episodes=2", "steps=20"])
    racing = load_config(CarRacingCollectConfig, overrides=["episodes=1", "steps=30"])
    synthetic = SyntheticDrive(seconds=6.0)
    write_csv(folder / "drive.csv", measurements(synthetic, drive(synthetic)))
    import_recording("csv", folder / "drive.csv", CSV_MAP, folder / "imported.mcap")
    return {
        "bicycle": Path(collect_bicycle(bicycle, folder / "bicycle.mcap", progress=False)["path"]),
        "planned": Path(collect_bicycle(planned, folder / "planned.mcap", progress=False)["path"]),
        "carracing": Path(collect_carracing(racing, folder / "carracing.mcap", progress=False)["path"]),
        "imported": folder / "imported.mcap",  # its raw topic /lfbl/raw/csv as well as its steps
        "format 2": FORMAT_2,  # a log lfbl wrote before format 3 (no data CRC): read as old logs are
    }


def records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of every top-level record."""
    out, pos = [], len(MAGIC)
    while pos < len(data) - len(MAGIC):
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out.append((data[pos], pos, pos + 9 + length))
        pos += 9 + length
    return out


def damaged(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """One damaged copy: a cut, a flipped byte, a message index byte set to 0x0B, or an opcode changed."""
    kind = rng.choice(["cut", "flip", "index", "opcode"], p=[0.2, 0.4, 0.1, 0.3])
    out = bytearray(data)
    if kind == "cut":
        return str(kind), bytes(out[: rng.integers(0, len(data))])
    if kind == "flip":
        offset = rng.integers(0, len(data))
        out[offset] ^= int(rng.integers(1, 256))
        return str(kind), bytes(out)
    table = records(data)
    if kind == "index":
        _, start, end = table[rng.choice([i for i, r in enumerate(table) if r[0] == 0x07])]
        out[rng.integers(start + 9, end)] = 0x0B
        return str(kind), bytes(out)
    _, start, _ = table[rng.integers(0, len(table))]
    out[start] = int(rng.choice([o for o in OPCODES if o != out[start]]))
    return str(kind), bytes(out)


def lfbl_read(path: Path):
    """(log or None, warned, traceback text or '')."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            log = read_log(path)
        except LogFormatError:
            return None, True, ""
        except Exception as err:  # what the campaign counts: anything but a one-line refusal
            return None, True, f"{type(err).__name__}: {err}"
    return log, bool(caught), ""


def raw_read(path: Path):
    """(raw values by column or None, warned, traceback text or '') of ``lfbl-import log``'s reading."""
    try:
        recording = read_source("log", path, CSV_MAP)
    except LfblError:
        return None, True, ""
    except Exception as err:
        return None, True, f"{type(err).__name__}: {err}"
    return recording.raw[0].values, bool(recording.warnings), ""


def changed_raw(values: dict, reference: dict) -> bool:
    """Whether raw values read without a warning differ from the undamaged log's."""
    return values.keys() != reference.keys() or not all(
        np.array_equal(values[k], reference[k], equal_nan=True) for k in reference
    )


def changed_rows(log, reference) -> int:
    got = log.steps.drop("complete")
    want = reference.steps.drop("complete").join(got.select("episode", "step"), on=["episode", "step"])
    if got.height != want.height:
        return abs(got.height - want.height)
    key = ["episode", "step"]
    return 0 if got.sort(key).equals(want.sort(key)) else got.height


def mcap_core(folder: Path, paths: list[Path]) -> dict[str, dict]:
    script = folder / "mcap_core_count.mjs"
    shutil.copy(Path(__file__).with_name("mcap_core_count.mjs"), script)
    result = subprocess.run(
        ["node", str(script)], input="\n".join(map(str, paths)), capture_output=True, text=True, check=True
    )
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    return {row["path"]: row for row in rows}


def _count(read: int | str) -> int:
    """Messages @mcap/core read: a number, "incomplete: N" (N read before it stopped), or an error."""
    if isinstance(read, int):
        return read
    return int(read.split(": ")[1]) if read.startswith("incomplete: ") else 0


def _bare_messages(data: bytes) -> int:
    """Message records outside any chunk (lfbl writes none: a changed opcode makes one), which a
    streaming reader counts and lfbl drops."""
    try:
        return sum(op == 0x05 for op, _, _ in records(data))
    except struct.error:  # a cut inside a record's framing
        return 0


def python_count(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=2000, help="damaged files in all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--mcap-core", type=Path, help="a folder with @mcap/core, @mcap/support, @mcap/nodejs"
    )
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        sources = logs(folder)
        references = {name: read_log(path) for name, path in sources.items()}
        raw_reference = raw_read(sources["imported"])[0]
        counts, cases = collections.Counter(), []
        for i in range(args.files):
            name = list(sources)[i % len(sources)]
            kind, data = damaged(sources[name].read_bytes(), rng)
            path = folder / f"{i:05d}-{name.replace(' ', '')}-{kind}.mcap"
            path.write_bytes(data)
            log, warned, error = lfbl_read(path)
            counts[kind] += 1
            counts["tracebacks"] += bool(error)
            counts["refused"] += log is None and not error
            counts["changed rows"] += changed_rows(log, references[name]) if log is not None else 0
            if name == "imported":
                values, raw_warned, error = raw_read(path)
                counts["tracebacks"] += bool(error)
                counts["raw changed silently"] += (
                    values is not None and not raw_warned and changed_raw(values, raw_reference)
                )
                if error:
                    print(f"{path.name}: lfbl-import log: {error}")
            fixed = path.with_suffix(".fixed.mcap")
            try:
                recover(path, fixed)
            except (LogFormatError, FileExistsError):
                fixed = None
            except Exception as err:
                counts["tracebacks"] += 1
                print(f"{path.name}: recover: {type(err).__name__}: {err}")
                fixed = None
            if fixed is not None:
                again, _, error = lfbl_read(fixed)
                counts["tracebacks"] += bool(error)
                counts["changed rows"] += changed_rows(again, references[name]) if again is not None else 0
            cases.append((path, name, log is not None and not warned, fixed))
        kinds = ", ".join(f"{counts[k]} {k}" for k in ("cut", "flip", "index", "opcode"))
        print(f"{args.files} damaged files ({kinds})")
        print(
            f"lfbl: {counts['tracebacks']} tracebacks, {counts['changed rows']} changed rows, "
            f"{counts['refused']} refused in one line; lfbl-import log: "
            f"{counts['raw changed silently']} files whose raw values changed without a warning"
        )
        if args.mcap_core is None:
            return
        for name, path in sources.items():
            shutil.copy(path, folder / f"reference-{name.replace(' ', '')}.mcap")
        paths = (
            [p for p, *_ in cases]
            + [f for *_, f in cases if f]
            + [folder / f"reference-{n.replace(' ', '')}.mcap" for n in sources]
        )
        core = mcap_core(args.mcap_core, paths)
        whole = {n: core[str(folder / f"reference-{n.replace(' ', '')}.mcap")] for n in sources}
        silent, silent_names, bad_recoveries, core_lost, core_more, more_names = 0, [], 0, 0, 0, []
        for path, name, quiet, fixed in cases:
            row = core[str(path)]
            lost = row["indexed"] != whole[name]["indexed"] or row["streamed"] != whole[name]["streamed"]
            core_lost += lost
            if quiet and lost:
                silent += 1
                silent_names.append(f"{path.name}: {row}")
            kept = python_count(fixed) if fixed is not None else 0
            bare = _bare_messages(path.read_bytes())  # garbage a changed opcode made, which lfbl drops
            if max(_count(row["indexed"]), _count(row["streamed"]) - bare) > kept:
                core_more += 1
                more_names.append(f"{path.name}: @mcap/core {row}, recovered {kept}")
            if fixed is not None:
                got = core[str(fixed)]
                if not (got["indexed"] == got["streamed"] == kept):
                    bad_recoveries += 1
                    print(f"{fixed.name}: @mcap/core {got}, mcap (Python) {kept}")
        print(f"files where @mcap/core reads more messages than recover keeps: {core_more}")
        for line in more_names[:10]:
            print("  " + line)
        recovered = sum(f is not None for *_, f in cases)
        print(f"files @mcap/core loses or refuses messages of (indexed or streamed): {core_lost}")
        print(f"files lfbl reads without a warning while @mcap/core loses or refuses messages: {silent}")
        for line in silent_names[:10]:
            print("  " + line)
        print(f"recovered files: {recovered}; of them not read completely by @mcap/core: {bad_recoveries}")


if __name__ == "__main__":
    main()
