"""``python -m analysis.tyre_laps_report RUN``: drive every exported law of a tyre-car run around unseen
roads at each grip fraction and write RUN/laps/ (laps.csv, laps.json, laps.md, tracking_vs_grip.png,
config.toml), its offline scores beside its drive and the correction the rule chose before it.

RUN is what ``make tyres`` writes: RUN/laws/NAME.onnx (``lfbl-learn law``) and RUN/learn/choice.json
(``lfbl-learn choose --json``, the choice made before any drive); a law's NAME is its learner folder's.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from analysis.tyre_laps import LapsConfig, OnnxLaw, drive_laps
from collectors.plants.tyre_car import MODELS
from lfbl_data.errors import LfblError

HEADLINE_GRIP = 0.8
"""the grip fraction the headline compares laws at (issue #39)"""


def completed(row: dict) -> bool:
    """A lap finished without a spin, without getting lost and without a moment off the road."""
    return row["finished"] and row["off_road_s"] == 0.0


def lap_error(row: dict, config: LapsConfig) -> float:
    """The lap's RMS lateral error [m], or the abort distance for a lap not completed on the road (so
    a lap that ends early never scores better than one that goes round)."""
    return row["rms_lateral"] if completed(row) else config.abort_distance


def summarize(rows: list[dict], config: LapsConfig) -> dict[str, dict[float, dict]]:
    """Per law and grip fraction: laps completed on the road, spins, lost, time off the road, the mean
    lap error (:func:`lap_error`) and, over the completed laps, the mean RMS and largest lateral and
    along-track error and lap time."""
    out: dict[str, dict[float, dict]] = {}
    for row in rows:
        out.setdefault(row["law"], {}).setdefault(row["grip"], []).append(row)
    for by_grip in out.values():
        for grip, group in by_grip.items():
            done = [r for r in group if completed(r)]

            def mean(key: str, of: list[dict] = done) -> float | None:
                return float(np.mean([r[key] for r in of])) if of else None

            by_grip[grip] = {
                "tracks": len(group), "completed": len(done),
                "spins": sum(r["spun"] for r in group), "lost": sum(r["lost"] for r in group),
                "off_road_s": float(sum(r["off_road_s"] for r in group)),
                "lap_error": float(np.mean([lap_error(r, config) for r in group])),
                "rms_lateral": mean("rms_lateral"), "max_lateral": mean("max_lateral"),
                "rms_along": mean("rms_along"), "max_along": mean("max_along"),
                "lap_time": mean("lap_time"), "reference_lap_time": mean("reference_lap_time", group),
            }  # fmt: skip
    return out


def nominal_limit(summary: dict, grips: tuple[float, ...]) -> float | None:
    """The lowest grip fraction at which a nominal lap leaves the road, spins or is lost."""
    nominal = summary.get("nominal", {})
    failed = [g for g in grips if g in nominal and nominal[g]["completed"] < nominal[g]["tracks"]]
    return min(failed) if failed else None


def headline(summary: dict, choice: dict | None, config: LapsConfig) -> dict:
    """The issue's figures: at :data:`HEADLINE_GRIP` the chosen law's cut of the mean RMS lateral
    error against the nominal (over the roads both completed), its time off the road and spins; at
    the grip where the nominal first fails, the laps the chosen law completes."""
    chosen = None if choice is None else choice["chosen"]
    out: dict = {"chosen": chosen, "why": None if choice is None else choice["why"], "grip": HEADLINE_GRIP}
    if chosen in summary and "nominal" in summary and HEADLINE_GRIP in summary[chosen]:
        law, nominal = summary[chosen][HEADLINE_GRIP], summary["nominal"][HEADLINE_GRIP]
        out |= {"chosen_at_headline": law, "nominal_at_headline": nominal}
        if law["rms_lateral"] is not None and nominal["rms_lateral"] is not None:
            out["rms_lateral_cut"] = 1.0 - law["rms_lateral"] / nominal["rms_lateral"]
    limit = nominal_limit(summary, config.grips)
    out["nominal_first_fails_at"] = limit
    if limit is not None and chosen in summary:
        out["chosen_completed_there"] = summary[chosen][limit]["completed"]
    return out


def drive_outcome(by_grip: dict[float, dict]) -> float:
    """How well a law drove, higher better: minus its mean lap error (:func:`lap_error`) over every
    road and grip fraction, so laps completed count first and their RMS lateral error after."""
    return -float(np.mean([s["lap_error"] for s in by_grip.values()]))


def rank_agreement(summary: dict, choice: dict | None) -> dict[str, float | None]:
    """Spearman's ρ of each offline score (lfbl-learn choose's, lower better) with the drive
    (:func:`drive_outcome`), over the laws that have both."""
    from learners.choice import rank_correlations

    if choice is None:
        return {}
    return rank_correlations(choice["scores"], {law: drive_outcome(s) for law, s in summary.items()})


def law_styles(laws: list[str]) -> dict[str, dict]:
    """A colour, line style and marker for each law, no two alike: the ten colours of matplotlib's
    cycle, then again dashed with squares, then dotted with triangles (a run of 14 laws drew two in
    each of four colours before)."""
    colours = [f"C{i}" for i in range(10)]
    looks = [("-", "o"), ("--", "s"), (":", "^"), ("-.", "D")]
    return {
        law: {"color": colours[i % 10], "linestyle": looks[i // 10 % 4][0], "marker": looks[i // 10 % 4][1]}
        for i, law in enumerate(laws)
    }


def draw(summary: dict, config: LapsConfig, path: Path) -> Path:
    """Tracking error against grip fraction per law (left: mean RMS lateral error of the laps
    completed on the road; right: those laps, of the roads)."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (error_axis, laps_axis) = plt.subplots(1, 2, figsize=(11, 4.6), layout="constrained")
    styles = law_styles(list(summary))
    for law, by_grip in summary.items():
        grips = sorted(by_grip)
        rms = [np.nan if by_grip[g]["rms_lateral"] is None else by_grip[g]["rms_lateral"] for g in grips]
        percent = [100 * g for g in grips]
        error_axis.plot(percent, rms, label=law, **styles[law])
        laps_axis.plot(percent, [by_grip[g]["completed"] for g in grips], **styles[law])
    error_axis.set_yscale("log")
    error_axis.set_xlabel("target fraction of the tyres' grip [%]")
    error_axis.set_ylabel("RMS lateral tracking error [m]\n(mean over the laps completed)")
    laps_axis.set_xlabel("target fraction of the tyres' grip [%]")
    laps_axis.set_ylabel(f"laps completed on the road (of {config.tracks})")
    laps_axis.set_ylim(-0.5, config.tracks + 0.5)
    laps_axis.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    every = sorted({100 * g for by_grip in summary.values() for g in by_grip})
    for axis in (error_axis, laps_axis):
        axis.grid(alpha=0.3)
        axis.set_xticks(every)  # both panels on the grips driven, whichever laps completed
        axis.set_xlim(every[0] - 3, every[-1] + 3)
    last = config.seed + config.tracks - 1
    fig.suptitle(
        f"The tyre car ({MODELS[config.model]}) on {config.tracks} unseen roads "
        f"(seeds {config.seed}–{last}), each law an ONNX graph"
    )
    fig.legend(loc="outside lower center", ncol=min(len(summary), 6))  # below both: no line hidden
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _number(value: float | None, form: str = ".3f") -> str:
    return "—" if value is None else format(value, form)


def markdown(summary: dict, choice: dict | None, top: dict, rho: dict, config: LapsConfig) -> str:
    """laps.md: the headline, each law's offline scores beside its drive, and the table per grip."""
    g = HEADLINE_GRIP
    lines = [
        f"# The tyre car's laps ({MODELS[config.model]}; {config.tracks} roads, seeds {config.seed}–"
        f"{config.seed + config.tracks - 1})",
        "",
    ]
    if choice is not None:
        lines += [
            f"Chosen before any drive (`lfbl-learn choose`): **{choice['chosen']}**, {choice['why']}.",
            "",
        ]
    if "rms_lateral_cut" in top:
        lines.append(
            f"At {100 * g:.0f} % of the grip it cuts the RMS lateral error by "
            f"{100 * top['rms_lateral_cut']:.1f} % against the nominal law."
        )
    if top.get("nominal_first_fails_at") is not None:
        there = (
            f"the chosen law completes {top['chosen_completed_there']} of {config.tracks} there."
            if "chosen_completed_there" in top
            else "no law chosen before the drive was driven (RUN/learn/choice.json)."
        )
        limit = 100 * top["nominal_first_fails_at"]
        lines.append(f"The nominal law first fails a lap at {limit:.0f} % of the grip; {there}")
    lines += [
        "",
        "| law | one-step loss | open loop 25 | input gain | laps, every grip | mean lap error [m] | "
        f"laps at {100 * g:.0f} % | spins | off road [s] | RMS lateral [m] | largest lateral [m] |",
        "| --- " + "| ---: " * 10 + "|",
    ]
    scores = {} if choice is None else choice["scores"]
    for law, by_grip in summary.items():
        s, d = scores.get(law, {}), by_grip.get(g, {})
        done, total = (sum(b[k] for b in by_grip.values()) for k in ("completed", "tracks"))
        lines.append(
            f"| {law} | {_number(s.get('one_step_loss'), '.4g')} | {_number(s.get('open_loop_25'), '.4g')} | "
            f"{_number(s.get('gain'), '.2f')} | {done}/{total} | {-drive_outcome(by_grip):.3f} | "
            + (
                f"{d['completed']}/{d['tracks']} | {d['spins']} | {d['off_road_s']:.2f} | "
                f"{_number(d['rms_lateral'])} | {_number(d['max_lateral'])} |"
                if d
                else "— | — | — | — | — |"
            )
        )
    if rho:
        ranked = ", ".join(f"{k} {_number(v, '+.2f')}" for k, v in rho.items())
        lines += [
            "",
            "Spearman ρ of each offline score with the drive (minus the mean lap error over every road "
            f"and grip, a lap not completed counting {config.abort_distance:g} m): {ranked}.",
        ]
    return "\n".join([*lines, "", *grip_table(summary)]) + "\n"


def grip_table(summary: dict) -> list[str]:
    """laps.md's table of every law at every grip fraction."""
    lines = [
        "| law | grip | laps | spins | lost | off road [s] | RMS lateral [m] | RMS along [m] |",
        "| --- " + "| ---: " * 7 + "|",
    ]
    for law, by_grip in summary.items():
        for grip, d in sorted(by_grip.items()):
            lines.append(
                f"| {law} | {100 * grip:.0f} % | {d['completed']}/{d['tracks']} | {d['spins']} | "
                f"{d['lost']} | {d['off_road_s']:.2f} | {_number(d['rms_lateral'])} | "
                f"{_number(d['rms_along'])} |"
            )
    return lines


def laws_of(run: Path, names: list[str] | None) -> dict[str, OnnxLaw]:
    """RUN/laws/NAME.onnx for each name (all of them when None), the nominal first."""
    folder = run / "laws"
    paths = sorted(folder.glob("*.onnx")) if names is None else [folder / f"{n}.onnx" for n in names]
    if missing := [p for p in paths if not p.is_file()]:
        raise LfblError(f"no law '{missing[0]}': export it with lfbl-learn law --out {missing[0]}")
    if not paths:
        raise LfblError(f"no laws in '{folder}': export them with lfbl-learn law (make tyres does)")
    paths.sort(key=lambda p: p.stem != "nominal")
    return {p.stem: OnnxLaw(p) for p in paths}


def lap_progress():
    """A ``drive_laps`` progress callback that prints each tenth of the longest lap once."""
    shown = [-1]

    def progress(done: int, total: int) -> None:
        if (tenth := 10 * done // total) > shown[0]:
            shown[0] = tenth
            print(f"  {10 * tenth:3d} % of the longest lap", flush=True)

    return progress


def write_laps(run: Path, config: LapsConfig, names: list[str] | None = None) -> dict:
    """Drive the run's laws (:func:`laws_of`) and write RUN/laps/; returns laps.json's content."""
    from lfbl_data.config import to_toml
    from lfbl_data.files import write_text

    laws = laws_of(run, names)
    choice_path = run / "learn" / "choice.json"
    choice = json.loads(choice_path.read_text()) if choice_path.is_file() else None
    cars = len(laws) * config.tracks * len(config.grips)
    print(
        f"driving {len(laws)} laws ({', '.join(laws)}) on {config.tracks} roads at "
        f"{len(config.grips)} grip fractions: {cars} cars ...",
        flush=True,
    )
    rows = drive_laps(laws, config, lap_progress())
    summary = summarize(rows, config)
    top, rho = headline(summary, choice, config), rank_agreement(summary, choice)
    out = run / "laps"
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "config.toml", to_toml(config))
    import polars as pl

    pl.DataFrame(rows).write_csv(out / "laps.csv")
    result = {
        "config": asdict(config),
        "headline": top,
        "spearman": rho,
        "summary": {law: {str(g): s for g, s in by.items()} for law, by in summary.items()},
    }
    write_text(out / "laps.json", json.dumps(result, indent=2))
    write_text(out / "laps.md", markdown(summary, choice, top, rho, config))
    draw(summary, config, out / "tracking_vs_grip.png")
    return result


def add_road_arguments(parser) -> None:
    """The options that set the laps' roads, grips, braking and tyre model (:func:`laps_config`)."""
    defaults = LapsConfig()
    parser.add_argument("--tracks", type=int, default=defaults.tracks, help="roads (default %(default)s)")
    parser.add_argument(
        "--seed", type=int, default=defaults.seed, help="the first road's seed (default %(default)s)"
    )
    parser.add_argument(
        "--grips", default=",".join(f"{g:g}" for g in defaults.grips), metavar="F,F,...",
        help="fractions of the tyres' grip, each in (0, 1.2] (default %(default)s)",
    )  # fmt: skip
    parser.add_argument(
        "--longitudinal", type=float, default=defaults.longitudinal, metavar="F",
        help="the friction ellipse's longitudinal axis, a fraction of its lateral one, in (0, 1] (default "
        "%(default)s: gentle braking, which keeps the car from spinning in bends)",
    )  # fmt: skip
    parser.add_argument(
        "--model", choices=MODELS, default=defaults.model,
        help="the tyre model the laps are driven on: std, single-track (default); mb, multi-body",
    )  # fmt: skip


def numbers(text: str, option: str, example: str) -> tuple[float, ...]:
    """A comma-separated list of numbers, or a one-line ConfigError naming ``option``."""
    from lfbl_data.config import ConfigError

    try:
        return tuple(float(g) for g in text.split(","))
    except ValueError:
        raise ConfigError(f"{option} {text!r}: give numbers separated by commas, e.g. {example}") from None


def laps_config(args) -> LapsConfig:
    """The LapsConfig of :func:`add_road_arguments`' options, each checked (a one-line ConfigError)."""
    from lfbl_data.config import ConfigError

    grips = numbers(args.grips, "--grips", "0.5,0.8,1")
    if not all(0 < g <= 1.2 for g in grips) or not 1 <= args.tracks <= 500:
        raise ConfigError("--grips must lie in (0, 1.2] and --tracks between 1 and 500")
    if not 0 < args.longitudinal <= 1:
        raise ConfigError(f"--longitudinal must lie in (0, 1], got {args.longitudinal}")
    return LapsConfig(
        tracks=args.tracks, seed=args.seed, grips=grips, model=args.model, longitudinal=args.longitudinal
    )


def main(argv: list[str] | None = None) -> int:
    from lfbl_data.cli import Parser, run_command

    parser = Parser(
        prog="python -m analysis.tyre_laps_report",
        description="Drive each law of a tyre-car run (RUN/laws/*.onnx, from lfbl-learn law) closed loop "
        "around unseen roads at each fraction of the tyres' grip, through onnxruntime, and write "
        "RUN/laps/: laps.csv (a row per lap), laps.json, laps.md (offline scores beside the drive, the "
        "correction lfbl-learn choose picked before it) and tracking_vs_grip.png.",
    )
    parser.add_argument("run", type=Path, metavar="RUN")
    add_road_arguments(parser)
    parser.add_argument("--laws", nargs="+", metavar="NAME", help="only these laws (RUN/laws/NAME.onnx)")
    args = parser.parse_args(argv)

    def run() -> None:
        config = laps_config(args)
        write_laps(args.run, config, args.laws)
        print(Path(args.run / "laps" / "laps.md").read_text())
        print(f"wrote {args.run / 'laps'}: laps.csv, laps.json, laps.md, tracking_vs_grip.png")

    return run_command(parser.prog, run)


if __name__ == "__main__":
    sys.exit(main())
