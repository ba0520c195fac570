"""``python -m analysis.tyre_gain_scan RUN``: how the tyre car's laps depend on a law's input gain alone.

The offline score ``input gain`` (:func:`learners.offline.input_gain`) reads how hard a law drives
each input for a unit v against the nominal law. This scan drives one law of the run (the nominal by
default) with that gain scaled by a factor f, one input at a time and nothing else changed, around the
same roads as :mod:`analysis.tyre_laps_report`, and writes RUN/gain-scan/ (scan.csv, a row a lap;
scan.json; scan.md; gain_scan.png; config.toml): what a learned law's gain costs in closed loop by
itself, apart from the drift it learned with it.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from analysis.tyre_laps import LapsConfig, OnnxLaw, drive_laps
from analysis.tyre_laps_report import (
    add_road_arguments,
    grip_table,
    lap_progress,
    laps_config,
    laws_of,
    numbers,
    summarize,
)
from collectors.plants.tyre_car import MODELS
from lfbl_data.config import ConfigError

INPUTS = ("acceleration", "slip rate")
"""the law's inputs u, in order: the commanded acceleration and the slip rate (the steering's)"""
FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0, 4.0)


class ScaledGain:
    """``law`` with the gain of input ``index`` on v scaled by ``factor``: u_i(x, 0) + f (u_i(x, v) −
    u_i(x, 0)), the other input as it was. For the affine laws lfbl exports (u = β(x) + α(x) v) that
    scales row i of α by f, which ``input gain`` reads as f. Only the v-part is scaled: a learned law's
    drift β(x) keeps the inverse gain it was learned with (direct's, its slip-rate gain scaled back to
    the nominal's, completes no lap), so the scan is clean for the nominal law, whose β is the model's."""

    def __init__(self, law: OnnxLaw, index: int, factor: float) -> None:
        self.law, self.index, self.factor = law, index, factor
        self.model, self.columns = law.model, law.columns

    def __call__(self, signals: dict[str, np.ndarray], v: np.ndarray) -> np.ndarray:
        free, driven = self.law(signals, np.zeros_like(v)), self.law(signals, v)
        out = driven.copy()
        i = self.index
        out[:, i] = free[:, i] + self.factor * (driven[:, i] - free[:, i])
        return out


def scanned_laws(law: OnnxLaw, factors: tuple[float, ...]) -> dict[str, ScaledGain]:
    """One law per input and factor, named ``INPUT ×F``; factor 1 (the law itself) once, as ``×1``."""
    laws = {"×1": ScaledGain(law, 0, 1.0)}
    for i, name in enumerate(INPUTS):
        laws |= {f"{name} ×{f:g}": ScaledGain(law, i, f) for f in factors if f != 1.0}
    return laws


def by_factor(summary: dict) -> dict[str, dict[float, dict]]:
    """The summary (per scanned law and grip) as per input: factor → grip → summary; ×1 in each."""
    out: dict[str, dict[float, dict]] = {name: {} for name in INPUTS}
    for law, by_grip in summary.items():
        if law == "×1":
            for name in INPUTS:
                out[name][1.0] = by_grip
        else:
            name, factor = law.rsplit(" ×", 1)
            out[name][float(factor)] = by_grip
    return {name: dict(sorted(scan.items())) for name, scan in out.items()}


def markdown(scan: dict, law: str, config: LapsConfig, summary: dict) -> str:
    """scan.md: laps completed and the RMS lateral error per input, factor and grip."""
    grips = sorted({g for by in summary.values() for g in by})
    head = " | ".join(f"{100 * g:.0f} %" for g in grips)
    lines = [
        f"# The law '{law}' with one input's gain scaled ({MODELS[config.model]}; {config.tracks} roads, "
        f"seeds {config.seed}–{config.seed + config.tracks - 1})",
        "",
        "Laps completed on the road of the roads driven (RMS lateral error of those, m), per grip:",
        "",
        f"| input | gain × | {head} | laps, every grip |",
        "| --- | ---: " + "| ---: " * len(grips) + "| ---: |",
    ]
    for name, factors in scan.items():
        for factor, by_grip in factors.items():
            cells = []
            for g in grips:
                d = by_grip[g]
                rms = "" if d["rms_lateral"] is None else f" ({d['rms_lateral']:.3f})"
                cells.append(f"{d['completed']}/{d['tracks']}{rms}")
            done = sum(d["completed"] for d in by_grip.values())
            total = sum(d["tracks"] for d in by_grip.values())
            lines.append(f"| {name} | {factor:g} | {' | '.join(cells)} | {done}/{total} |")
    return "\n".join([*lines, "", *grip_table(summary)]) + "\n"


def draw(scan: dict, law: str, config: LapsConfig, path: Path) -> Path:
    """Per input (a row of panels): laps completed and the RMS lateral error against the gain factor,
    a line per grip fraction."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(scan), 2, figsize=(11, 3.6 * len(scan)), squeeze=False)
    for (name, factors), (laps_axis, error_axis) in zip(scan.items(), axes, strict=True):
        f = list(factors)
        for grip in sorted(next(iter(factors.values()))):
            rms = [
                np.nan if factors[k][grip]["rms_lateral"] is None else factors[k][grip]["rms_lateral"]
                for k in f
            ]
            (line,) = laps_axis.plot(f, [factors[k][grip]["completed"] for k in f], marker="o")
            error_axis.plot(f, rms, marker="o", color=line.get_color(), label=f"{100 * grip:.0f} % grip")
        for axis in (laps_axis, error_axis):
            axis.set_xscale("log")
            axis.set_xticks(f, [f"{k:g}" for k in f])
            axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            axis.axvline(1.0, color="grey", lw=0.8, ls="--")
            axis.grid(alpha=0.3)
            axis.set_xlabel(f"the {name}'s gain on v, × the law's")
        laps_axis.set_ylabel(f"laps completed on the road (of {config.tracks})")
        laps_axis.set_ylim(-0.5, config.tracks + 0.5)
        laps_axis.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        error_axis.set_yscale("log")
        plain = matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}")
        error_axis.yaxis.set_major_formatter(plain)
        error_axis.yaxis.set_minor_formatter(plain)
        error_axis.yaxis.set_minor_locator(matplotlib.ticker.LogLocator(subs=(2, 3, 5)))
        error_axis.set_ylabel("RMS lateral error [m]\n(laps completed)")
        error_axis.legend(fontsize=8)
    fig.suptitle(
        f"The law '{law}' with one input's gain scaled: the tyre car ({MODELS[config.model]}) on "
        f"{config.tracks} roads (seeds {config.seed}–{config.seed + config.tracks - 1})"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_scan(run: Path, config: LapsConfig, law: str, factors: tuple[float, ...]) -> dict:
    """Drive the scanned laws of RUN/laws/LAW.onnx and write RUN/gain-scan/; returns scan.json's content."""
    import polars as pl

    from lfbl_data.config import to_toml
    from lfbl_data.files import write_text

    laws = scanned_laws(laws_of(run, [law])[law], factors)
    print(f"driving '{law}' with {len(laws)} gains on {config.tracks} roads at {len(config.grips)} grips: "
          f"{len(laws) * config.tracks * len(config.grips)} cars ...", flush=True)  # fmt: skip
    rows = drive_laps(laws, config, lap_progress())
    summary = summarize(rows, config)
    scan = by_factor(summary)
    out = run / "gain-scan"
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "config.toml", to_toml(config))
    pl.DataFrame(rows).write_csv(out / "scan.csv")
    as_json = {
        name: {f"{f:g}": {str(g): s for g, s in by.items()} for f, by in fs.items()}
        for name, fs in scan.items()
    }
    result = {"law": law, "factors": list(factors), "config": asdict(config), "scan": as_json}
    write_text(out / "scan.json", json.dumps(result, indent=2))
    write_text(out / "scan.md", markdown(scan, law, config, summary))
    draw(scan, law, config, out / "gain_scan.png")
    return result


def main(argv: list[str] | None = None) -> int:
    from lfbl_data.cli import Parser, run_command

    parser = Parser(
        prog="python -m analysis.tyre_gain_scan",
        description="Drive one law of a tyre-car run (RUN/laws/LAW.onnx) with its gain on v scaled, one "
        "input at a time (acceleration, slip rate), around the laps' roads, and write RUN/gain-scan/: "
        "scan.csv, scan.json, scan.md, gain_scan.png. What a law's input gain (lfbl-learn choose's 'gain') "
        "costs in closed loop by itself.",
    )
    parser.add_argument("run", type=Path, metavar="RUN")
    parser.add_argument(
        "--law", default="nominal", help="the law scanned, RUN/laws/LAW.onnx (default nominal)"
    )
    parser.add_argument(
        "--factors", default=",".join(f"{f:g}" for f in FACTORS), metavar="F,F,...",
        help="the gain factors, each in [0.05, 20] (default %(default)s; 1, the law itself, always driven)",
    )  # fmt: skip
    add_road_arguments(parser)
    # a diagnostic, so by default the development roads (900–907), never an evaluation set
    parser.set_defaults(tracks=8, seed=900, grips="0.5,0.6,0.7,0.8,0.9")
    args = parser.parse_args(argv)

    def run() -> None:
        factors = numbers(args.factors, "--factors", "0.5,2,4")
        if not all(0.05 <= f <= 20 for f in factors):
            raise ConfigError(f"--factors must lie in [0.05, 20], got {args.factors}")
        config = laps_config(args)
        write_scan(args.run, config, args.law, tuple(dict.fromkeys(factors)))
        print((args.run / "gain-scan" / "scan.md").read_text())
        print(f"wrote {args.run / 'gain-scan'}: scan.csv, scan.json, scan.md, gain_scan.png")

    return run_command(parser.prog, run)


if __name__ == "__main__":
    sys.exit(main())
