"""The E3 part of a run's report: the stack driven on evaluation tracks by each controller.

``RUN/eval/NAME.mcap`` holds one episode per track seed, recorded by ``lfbl-collect carracing --policy
stack [--controller ...] --track-seeds ...``; NAME names the controller (nominal, lstsq, sac, ...).
Every number is computed from those logs: the env's own episode score (the sum of its rewards),
tiles visited, whether the lap was completed and in how long, how often the car left the road
entirely, and the per-step LFBL loss ‖B̄v − H‖² of the stack's virtual input.
"""

from __future__ import annotations

import dataclasses
import tomllib
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import polars as pl

from analysis.drive_scores import carracing_section
from analysis.figures import LEARNED, _save, score_figure
from collectors.collection.carracing import CarRacingCollectConfig
from collectors.racing.reference import (
    TrackReference,
    curvature,
    friction_circle_lap_time,
    limit_lap_time,
    segment_times,
    speed_profile,
    standing_profile,
)
from collectors.racing.stack_config import StackConfig
from lfbl_data import Log, lfbl_loss, read_log
from lfbl_data.config import ConfigError, from_dict

OUT_OF_PLAYFIELD = -100.0
"""CarRacing's reward when the car leaves the playfield (it also ends the episode)."""


def eval_logs(run: Path, cache: Path) -> tuple[dict[str, Log], list[str]]:
    """The CarRacing stack logs in RUN/eval/ (files or fanned-out folders), and what could not be read."""
    logs, problems = {}, []
    folder = run / "eval"
    paths = sorted(folder.glob("*.mcap")) + sorted(p for p in folder.glob("*") if p.is_dir())
    paths.sort(key=lambda p: p.name.removesuffix(".mcap") != "nominal")  # the baseline first
    for path in paths:
        name = path.name.removesuffix(".mcap")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                log = read_log(path, cache_dir=cache)
        except Exception as err:
            problems.append(f"eval/{path.name} could not be read: {err}")
            continue
        if log.plant_kind == "carracing":
            logs[name] = log
    return logs, problems


STUCK_SPEED = 2.0
"""Below this speed [units/s] for STUCK_STEPS steps in a row (after the start) the car is stuck."""
STUCK_STEPS = 50


def centre_distance(log: Log) -> np.ndarray:
    """Per step, the distance [units] from the car's centre of mass to its track's centreline."""
    distance = np.full(log.steps.height, np.nan)
    episodes = log.steps["episode"].to_numpy()
    for row in log.tracks.iter_rows(named=True):
        mine = episodes == row["episode"]
        points = np.array([[p["x"], p["y"]] for p in row["centerline"]])
        a, b = points, np.roll(points, -1, axis=0)
        car = log.steps.filter(pl.col("episode") == row["episode"]).select("x.p_x", "x.p_y").to_numpy()
        along = b - a
        t = np.clip(np.einsum("nmk,mk->nm", car[:, None] - a, along) / np.sum(along**2, axis=1), 0, 1)
        nearest = a + t[..., None] * along
        distance[mine] = np.linalg.norm(car[:, None] - nearest, axis=2).min(axis=1)
    return distance


def _moments(flag: pl.Expr) -> pl.Expr:
    """How many times ``flag`` turns on within an episode."""
    return (flag & ~flag.shift(1, fill_value=False)).sum()


def episode_scores(log: Log, loss: np.ndarray) -> pl.DataFrame:
    """Per episode: track seed, score, tiles visited of the track's, lap completed, lap time [s] (null
    when not completed), off-track moments counted three ways (all four wheels off the road, any
    wheel off, the car's centre farther from the centreline than the road's half width), stuck
    moments (under STUCK_SPEED for STUCK_STEPS steps), the stack's spin recoveries, the mean of
    ``loss`` (the LFBL loss of each step, from :func:`stack_loss`), and how it drove: mean speed,
    corner speed (the slowest tenth of the steps' speeds) and the share of steps with the brake on."""
    half_width = log.tracks["half_width"].max() if log.tracks.height else np.inf
    slow = pl.col("x.V") < STUCK_SPEED
    run = slow.cast(pl.Int32).rolling_sum(STUCK_STEPS, min_samples=1).over("episode") >= STUCK_STEPS
    steps = log.steps.with_columns(
        pl.Series("loss", loss),
        pl.Series("centre", centre_distance(log)),
    ).with_columns((run & (pl.col("step") >= STUCK_STEPS)).alias("stuck"))
    per = steps.group_by("episode", maintain_order=True).agg(
        pl.col("reward").sum().alias("score"),
        pl.col("tiles").max().alias("tiles_visited"),
        pl.col("reward").last().alias("last_reward"),
        _moments(pl.col("extra.on_road") == 0).alias("off_track"),
        _moments(pl.col("extra.on_road") < 1).alias("wheel_off"),
        _moments(pl.col("centre") > half_width).alias("centre_off"),
        _moments(pl.col("stuck")).alias("stuck"),
        _moments(pl.col("recovering").fill_null(False)).alias("recoveries"),
        pl.col("loss").filter(pl.col("loss").is_finite()).mean().alias("mean_step_loss"),
        pl.col("x.V").mean().alias("mean_speed"),
        pl.col("x.V").quantile(0.1).alias("corner_speed"),
        (pl.col("command.brake") > 0).mean().alias("braking_share"),
    )
    table = (
        per.join(log.episodes.select("episode", "seed", "steps", "terminated"), on="episode")
        .join(log.tracks.select("episode", pl.col("tiles").alias("track_tiles")), on="episode")
        .with_columns(
            (pl.col("terminated") & (pl.col("last_reward") != OUT_OF_PLAYFIELD)).alias("lap_completed")
        )
        .with_columns(
            pl.when(pl.col("lap_completed")).then(pl.col("steps") * log.dt).otherwise(None).alias("lap_time")
        )
    )
    return table.select(
        pl.col("seed").alias("track_seed"),
        "score",
        "tiles_visited",
        "track_tiles",
        "lap_completed",
        "lap_time",
        "off_track",
        "wheel_off",
        "centre_off",
        "stuck",
        "recoveries",
        "mean_step_loss",
        "mean_speed",
        "corner_speed",
        "braking_share",
    )


def tracks_figure(logs: dict[str, Log], out: Path) -> Path:
    """Driven paths over each evaluation track, one panel per track seed, one line per controller."""
    first = next(iter(logs.values()))
    seeds = first.episodes["seed"].to_list()
    cols = min(5, len(seeds))
    rows = -(-len(seeds) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows + 0.4), squeeze=False)
    for ax in axes.flat[len(seeds) :]:
        ax.axis("off")
    for ax, seed in zip(axes.flat, seeds, strict=False):
        track = first.tracks.join(first.episodes.filter(pl.col("seed") == seed), on="episode")
        centre = track["centerline"][0].struct.unnest().select("x", "y").to_numpy()
        loop = np.vstack([centre, centre[:1]])
        ax.plot(*loop.T, color="0.82", lw=5.0, solid_capstyle="round", zorder=1)
        for i, (name, log) in enumerate(logs.items()):
            episode = log.episodes.filter(pl.col("seed") == seed)["episode"]
            if episode.is_empty():
                continue
            path = log.steps.filter(pl.col("episode") == episode[0]).select("x.p_x", "x.p_y").to_numpy()
            score = log.steps.filter(pl.col("episode") == episode[0])["reward"].sum()
            ax.plot(
                *path.T, lw=0.9, color=LEARNED[i % len(LEARNED)], label=f"{name} {score:.0f}", zorder=2 + i
            )
        ax.plot(*centre[0], "k>", ms=5, zorder=10)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"track seed {seed}", fontsize=9)
        ax.legend(fontsize=6.5, loc="best", title="score", title_fontsize=6.5)  # least over the paths
    fig.suptitle("E3: each controller's driven path over each evaluation track (grey: road; ▶ start)")
    return _save(fig, out)


def stack_settings(logs: dict[str, Log]) -> StackConfig | None:
    """The stack settings the first stack drive was recorded with (from its run info); None when no
    drive is the stack's, or its settings are not this version's (the figure then draws no limit)."""
    for log in logs.values():
        if log.run.policy == "stack" and log.run.config:
            try:
                return from_dict(CarRacingCollectConfig, tomllib.loads(log.run.config)).stack
            except (ConfigError, tomllib.TOMLDecodeError):
                return None
    return None


def speed_figure(
    logs: dict[str, Log], references: dict[int, TrackReference], out: Path, tracks: int = 3
) -> Path:
    """Speed along the first ``tracks`` evaluation tracks, one line per controller, beside the limits
    the stack plans with (its speed profile on its line from a standing start, as the limit lap
    drives it, dashed) and the friction circle's tighter one (dotted); no limit where ``references``
    (per track seed) has none."""
    first = next(iter(logs.values()))
    seeds = first.episodes["seed"].to_list()[:tracks]
    settings = stack_settings(logs)
    source = next((name for name, log in logs.items() if log.run.policy == "stack"), None)
    fig, axes = plt.subplots(len(seeds), 1, figsize=(8.0, 2.5 * len(seeds) + 0.5), squeeze=False)
    for ax, seed in zip(axes[:, 0], seeds, strict=True):
        track = first.tracks.join(first.episodes.filter(pl.col("seed") == seed), on="episode")
        centre = track["centerline"][0].struct.unnest().select("x", "y").to_numpy()
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
        if settings is not None and seed in references:
            reference, on_circle = references[seed], dataclasses.replace(settings, friction_circle=True)
            limit = standing_profile(reference.points, reference.speed, settings)  # from rest, as the lap
            circle = standing_profile(reference.points, speed_profile(reference.points, on_circle), on_circle)
            ax.plot(arc, limit, "k--", lw=1.0, label=f"limit ({source}'s speed profile)")
            ax.plot(arc, circle, "k:", lw=1.0, label="limit on the friction circle")
        for i, (name, log) in enumerate(logs.items()):
            episode = log.episodes.filter(pl.col("seed") == seed)["episode"]
            if episode.is_empty():
                continue
            steps = log.steps.filter(pl.col("episode") == episode[0])
            position = steps.select("y.p_x", "y.p_y").to_numpy()
            nearest = np.argmin(((position[:, None, :] - centre[None]) ** 2).sum(axis=2), axis=1)
            along = arc[nearest].astype(float)
            along[1:][np.diff(nearest) < -len(centre) // 2] = np.nan  # a lap's end: break the line
            ax.plot(along, steps["x.V"].to_numpy(), lw=1.0, color=LEARNED[i % len(LEARNED)], label=name)
        ax.set_title(f"track seed {seed}", fontsize=9)
        ax.set_ylabel("speed [units/s]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("distance along the centreline [units]")
    axes[0, 0].legend(fontsize=7, loc="lower right", ncol=2)
    fig.suptitle(
        "E3: speed along the track, per controller, against the planned limit and the friction circle's"
    )
    return _save(fig, out)


def stack_loss(log: Log) -> np.ndarray:
    """The per-step LFBL loss of a log's drive; all NaN for a driver that does not linearize (its
    logged v is zero, so ‖B̄v − H‖² would measure nothing)."""
    loss = lfbl_loss(log.steps, log.episodes, log.dt)
    return loss if log.run.policy == "stack" else np.full(len(loss), np.nan)


def loss_figure(losses: dict[str, np.ndarray], out: Path) -> Path:
    """The per-step LFBL loss of each controller's stack on the evaluation tracks, as a distribution
    (drivers without a loss, such as pursuit, are left out)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, (name, loss) in enumerate(losses.items()):
        loss = np.sort(loss[np.isfinite(loss)])
        if not loss.size:
            continue
        fraction = np.arange(1, len(loss) + 1) / len(loss)
        label = f"{name} (mean {loss.mean():.3g}, median {np.median(loss):.3g})"
        ax.plot(loss, fraction, color=LEARNED[i % len(LEARNED)], lw=1.6, label=label)
    ax.set_xscale("log")
    ax.set_xlabel("LFBL loss per step ‖B̄v − H‖² [Box2D units²]")
    ax.set_ylabel("fraction of steps with loss ≤ x")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("E3: how linear the stack's car answers v, per controller")
    return _save(fig, out)


def build_carracing_section(
    run: Path, out: Path, cache: Path
) -> tuple[dict, dict, dict[str, Path], list[str]]:
    """(metrics, offline scores against the drives, figures, problems) of RUN/eval/; empty when there
    are no CarRacing eval logs."""
    logs, problems = eval_logs(run, cache)
    if not logs:
        return {}, {}, {}, problems
    losses = {name: stack_loss(log) for name, log in logs.items()}
    references, settings = track_references(logs), stack_settings(logs)
    limits, segments = limit_laps(references, settings), limit_segments(references, settings)
    tables = {
        name: with_phases(with_limit(episode_scores(log, losses[name]), limits), log, references, segments)
        for name, log in logs.items()
    }
    metrics = {name: controller_metrics(t) for name, t in tables.items()}
    figures = {
        "carracing_tracks": tracks_figure(logs, out / "carracing_tracks.png"),
        "carracing_loss": loss_figure(losses, out / "carracing_loss.png"),
        "carracing_speed": speed_figure(logs, references, out / "carracing_speed.png"),
    }
    offline = carracing_section(run, logs, metrics, cache)
    if offline:
        figures["carracing_scores"] = score_figure(
            offline["scores"], offline["outcomes"], "mean score on the tracks", out / "carracing_scores.png"
        )
    return metrics, offline, figures, problems


def track_references(logs: dict[str, Log]) -> dict[int, TrackReference]:
    """The first stack drive's reference (line and speed profile) on each track seed the logs drove,
    built once for the limits and the speed figure; empty without the stack's settings."""
    settings = stack_settings(logs)
    references: dict[int, TrackReference] = {}
    for log in logs.values() if settings is not None else ():
        tracks = log.tracks.join(log.episodes.select("episode", "seed"), on="episode")
        for seed, centerline in zip(tracks["seed"].to_list(), tracks["centerline"], strict=True):
            if seed not in references:
                references[seed] = TrackReference(
                    centerline.struct.unnest().select("x", "y").to_numpy(), settings
                )
    return references


def limit_laps(references: dict[int, TrackReference], settings: StackConfig | None) -> pl.DataFrame:
    """Per track seed, the lap the stack's limits allow (its speed profile on its line from a standing
    start, :func:`~collectors.racing.reference.limit_lap_time`) and the lap on the friction circle
    (:func:`~collectors.racing.reference.friction_circle_lap_time`)."""
    seeds = list(references) if settings is not None else []
    return pl.DataFrame(
        {
            "track_seed": seeds,
            "limit_lap": [limit_lap_time(references[s], settings) for s in seeds],
            "circle_lap": [friction_circle_lap_time(references[s], settings) for s in seeds],
        },
        schema={"track_seed": pl.Int64, "limit_lap": pl.Float64, "circle_lap": pl.Float64},
    )


PHASES = ("speeding_up", "braking", "cornering")
"""The limit lap's phases a gap is split into: where its profile rises (or holds the top speed), falls,
or holds the cornering limit (V²κ at 99.9 % of the lateral grip or more)."""


def profile_phases(reference: TrackReference, settings: StackConfig) -> np.ndarray:
    """The phase (an index into PHASES) of each segment of the reference's line at its standing-start
    profile, the limit lap's."""
    profile = standing_profile(reference.points, reference.speed, settings)
    kappa = np.abs(curvature(reference.points, settings.curvature_window))
    cornering = profile**2 * kappa >= 0.999 * settings.lateral_at(profile)
    falling = np.roll(profile, -1) < profile - 1e-9
    return np.where(cornering, 2, np.where(falling, 1, 0))


Segments = tuple[np.ndarray, np.ndarray]
"""The limit lap's time [s] and phase (an index into PHASES) on each segment of a track's line."""


def limit_segments(
    references: dict[int, TrackReference], settings: StackConfig | None
) -> dict[int, Segments]:
    """Per track seed, the limit lap's :data:`Segments`, computed once for every drive on the track;
    empty without the stack's settings."""
    if settings is None:
        return {}
    return {
        seed: (segment_times(r.points, r.speed, settings), profile_phases(r, settings))
        for seed, r in references.items()
    }


def gap_by_phase(
    positions: np.ndarray, dt: float, reference: TrackReference, segments: Segments
) -> dict[str, float]:
    """Where a drive lost time [s] against the limit lap: its time over each segment of the reference's
    line minus the limit lap's (``segments``, :func:`limit_segments`), summed per phase
    (:data:`PHASES`), over the segments it drove (a lap ends at the last tile, a little before the
    line's first point). ``positions`` are the car's, dt apart, from the start."""
    points, arc, lap = reference.points, reference.arc, float(reference.arc[-1])
    nearest = np.argmin(((positions[:, None, :] - points[None]) ** 2).sum(axis=2), axis=1)
    along = arc[nearest] + np.einsum("ij,ij->i", positions - points[nearest], reference.tangent[nearest])
    along = np.unwrap(along, period=lap)
    along -= lap * np.round(along[0] / lap)  # the start is the line's first point: arc 0, not a lap
    along = np.maximum.accumulate(along)
    arrival = np.interp(arc, along, dt * np.arange(len(along)))
    driven = arc[1:] <= along[-1]
    limit, phase = segments
    lost = np.diff(arrival) - limit
    return {name: float(lost[driven & (phase == k)].sum()) for k, name in enumerate(PHASES)}


def with_limit(table: pl.DataFrame, limits: pl.DataFrame) -> pl.DataFrame:
    """The per-track table with the limits' laps and the gaps to them (lap time − limit lap) [s]."""
    joined = table.join(limits, on="track_seed", how="left", maintain_order="left")
    return joined.with_columns(
        (pl.col("lap_time") - pl.col("limit_lap")).alias("gap_to_limit"),
        (pl.col("lap_time") - pl.col("circle_lap")).alias("gap_to_circle"),
    )


def with_phases(
    table: pl.DataFrame, log: Log, references: dict[int, TrackReference], segments: dict[int, Segments]
) -> pl.DataFrame:
    """The per-track table with each completed lap's gap to the limit split by phase
    (``lost_speeding_up``, ``lost_braking``, ``lost_cornering`` [s], :func:`gap_by_phase` against
    ``segments``, :func:`limit_segments`; null for a lap not completed or a track without them)."""
    episodes: dict[int, list[int]] = {}
    for episode, seed in log.episodes.select("episode", "seed").iter_rows():
        episodes.setdefault(seed, []).append(episode)  # a seed driven twice: its episodes in order
    columns: dict[str, list[float | None]] = {name: [] for name in PHASES}
    for seed, lapped in zip(table["track_seed"].to_list(), table["lap_completed"].to_list(), strict=True):
        episode = episodes[seed].pop(0)
        gaps = dict.fromkeys(PHASES)
        if seed in segments and lapped:
            steps = log.steps.filter(pl.col("episode") == episode)
            positions = steps.select("y.p_x", "y.p_y").to_numpy()
            gaps = gap_by_phase(positions, log.dt, references[seed], segments[seed])
        for name in PHASES:
            columns[name].append(gaps[name])
    return table.with_columns(pl.Series(f"lost_{name}", columns[name], dtype=pl.Float64) for name in PHASES)


def _mean_gap(t: pl.DataFrame, column: str = "gap_to_limit") -> float | None:
    """The mean of a gap column over completed laps; None where the table has none (no stack
    settings to take the limit from, or no lap completed)."""
    gaps = t[column].drop_nulls() if column in t.columns else pl.Series([], dtype=pl.Float64)
    return float(gaps.mean()) if gaps.len() else None


def controller_metrics(t: pl.DataFrame) -> dict:
    """One controller's numbers over its evaluation tracks (the per-track rows included)."""
    loss = t["mean_step_loss"].drop_nans().drop_nulls()
    return {
        "mean_score": float(t["score"].mean()),
        "std_score": float(t["score"].std()) if t.height > 1 else 0.0,
        "min_score": float(t["score"].min()),
        "laps_completed": int(t["lap_completed"].sum()),
        "episodes": t.height,
        "mean_lap_time": float(t["lap_time"].mean()) if t["lap_time"].drop_nulls().len() else None,
        "mean_gap_to_limit": _mean_gap(t),
        "mean_gap_to_circle": _mean_gap(t, "gap_to_circle"),
        "mean_lost": {name: _mean_gap(t, f"lost_{name}") for name in PHASES},
        "mean_step_loss": float(loss.mean()) if loss.len() else float("nan"),
        "off_track": int(t["off_track"].sum()),
        "wheel_off": int(t["wheel_off"].sum()),
        "centre_off": int(t["centre_off"].sum()),
        "stuck": int(t["stuck"].sum()),
        "recoveries": int(t["recoveries"].sum()),
        "per_track": t.to_dicts(),
    }
