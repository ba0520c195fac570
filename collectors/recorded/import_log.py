"""``lfbl-import``'s work: a recorded source and its mapping in, an lfbl log out.

The log is an ordinary lfbl log of plant kind ``recorded`` (its episodes, steps, Foxglove poses and
paths), plus the source's raw values on ``/lfbl/raw/...`` topics, so nothing is lost and the import can
be redone with another mapping.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from collectors.plants.bicycle import BicycleParams
from collectors.plants.registry import PLANTS
from collectors.recorded.align import GAP_S, Cut, Grid, cut_episodes, derive_velocities, to_grid
from collectors.recorded.checks import (
    UnitError,
    check_ranges,
    clock_warnings,
    consistency_warnings,
    rate_warnings,
    value_warnings,
)
from collectors.recorded.mapping import ImportMap, check_mapping, mapped
from collectors.recorded.outliers import repair_outliers
from collectors.recorded.pedals import PedalMap, fit_pedal_map, pedal_warnings
from collectors.recorded.series import Recording, SourceError, clock_from_zero
from collectors.recorded.sources import read_source
from collectors.recorded.state import EpisodeSignals, episode_signals, measured_speed
from lfbl_data.config import to_toml
from lfbl_data.encode import EpisodeBatch
from lfbl_data.files import check_output, sha256_of
from lfbl_data.run_info import RUN_RECORD, RunInfo
from lfbl_data.splits import heldout_episodes
from lfbl_data.writer import LogWriter


def _sha256(path: Path) -> str:
    """SHA-256 of the source: a file, or every file of a bag's folder in path order."""
    return sha256_of(sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path])


def _pad(arrays: list[np.ndarray], length: int) -> np.ndarray:
    out = np.zeros((len(arrays), length, *arrays[0].shape[1:]))
    for i, a in enumerate(arrays):
        out[i, : len(a)] = a
    return out


def _accelerations(
    slices: list[dict[str, np.ndarray]], mapping: ImportMap, model: BicycleParams, dt: float
) -> tuple[list[np.ndarray], PedalMap | None]:
    """Each episode's applied acceleration per grid time: the command, or the pedal map's value for
    the pedals sent (the map fitted on the episodes the learners train on by default, and scored on
    the ones they hold out)."""
    if "accel" in slices[0]:
        return [s["accel"] for s in slices], None
    speeds = [episode_signals(s, np.zeros(len(s["heading"])), mapping, model).x[:, 3] for s in slices]
    pedals = {p: [s.get(p, np.zeros(len(s["throttle"]))) for s in slices] for p in ("throttle", "brake")}
    held = set(heldout_episodes(np.arange(len(slices))).tolist()) if len(slices) > 1 else set()

    def steps(episodes: list[int]) -> tuple[np.ndarray, ...]:
        """pedals, speed and the acceleration achieved over each step (the plant holds the pedals)."""
        return (
            *(np.concatenate([pedals[n][e][:-1] for e in episodes]) for n in ("throttle", "brake")),
            np.concatenate([speeds[e][:-1] for e in episodes]),
            np.concatenate([np.diff(speeds[e]) / dt for e in episodes]),
        )

    pedal_map = fit_pedal_map(*steps([e for e in range(len(slices)) if e not in held]))
    if held:
        pedal_map = dataclasses.replace(pedal_map, heldout_r2=pedal_map.r2_on(*steps(sorted(held))))
    throttle, brake = pedals["throttle"], pedals["brake"]
    return [pedal_map(t, b, v) for t, b, v in zip(throttle, brake, speeds, strict=True)], pedal_map


def _batch(episodes: list[EpisodeSignals], start_ns: np.ndarray, dt: float) -> EpisodeBatch:
    """The episodes as one padded batch: each ends where the recording was cut (truncated)."""
    length = np.array([len(e.u) for e in episodes])
    horizon, n = int(length.max()), len(episodes)
    return EpisodeBatch(
        x=_pad([e.x[:-1] for e in episodes], horizon),
        u=_pad([e.u for e in episodes], horizon),
        u_cmd=_pad([e.u for e in episodes], horizon),
        v=_pad([e.v for e in episodes], horizon),
        y=_pad([e.y[:-1] for e in episodes], horizon),
        ydot=_pad([e.ydot[:-1] for e in episodes], horizon),
        clipped=np.zeros((n, horizon), bool),
        speed_guard=_pad([e.speed_guard for e in episodes], horizon).astype(bool),
        length=length,
        terminated=np.zeros(n, bool),
        truncated=np.ones(n, bool),
        seed=np.arange(n),
        final_x=np.stack([e.x[-1] for e in episodes]),
        final_y=np.stack([e.y[-1] for e in episodes]),
        final_ydot=np.stack([e.ydot[-1] for e in episodes]),
        dt=dt,
        measured={n: _pad([e.measured[n] for e in episodes], horizon) for n in episodes[0].measured},
        start_ns=start_ns,
    )


def _run_info(
    kind: str,
    source: Path,
    mapping: ImportMap,
    model: BicycleParams,
    batch: EpisodeBatch,
    pedal_map: PedalMap | None,
    command: str,
    warnings: list[str],
    clock_shift_ns: int,
) -> RunInfo:
    """The imported log's ``lfbl.run`` record: the model, the mapping, the source and its digest."""
    valid = np.arange(batch.u.shape[1])[None, :] < batch.length[:, None]
    u = batch.u[valid]
    extra = {
        "source": str(source),
        "source_kind": kind,
        "source_sha256": _sha256(Path(source)),
        "signals": json.dumps({k: asdict(s) for k, s in mapped(mapping.signals).items()}),
        "episode_start_ns": json.dumps(batch.start_ns.tolist()),
        "clock_shift_ns": str(clock_shift_ns),
    }
    if pedal_map is not None:
        extra["pedal_map"] = json.dumps(pedal_map.to_json())
    if warnings:
        extra["import_warnings"] = json.dumps(warnings)
    return RunInfo(
        plant_kind="recorded",
        units=PLANTS["recorded"].units,
        command=command or f"lfbl-import {kind} {source}",
        policy="recorded",
        seed=0,
        dt=batch.dt,
        model=asdict(model),
        controller={"speed_floor": mapping.speed_floor, "beta_max": 1.5},
        # Nothing was clipped: the limits are the largest inputs the log holds.
        limits={
            name: float(max(np.abs(u[:, i]).max(), 1e-6)) for i, name in enumerate(("accel", "slip_rate"))
        },
        plant=None,
        config=to_toml(mapping),
        extra=extra,
    )


def _repair_warnings(shift: int, outliers: dict[str, int]) -> list[str]:
    """What the import changed in the source's values: a shifted clock, repaired glitches."""
    warnings = []
    if shift:
        warnings.append(
            f"the source's clock starts {shift / 1e9:.6g} s before 0: every time was shifted by that much "
            "(MCAP log times start at 0; the run record keeps it as clock_shift_ns)"
        )
    if outliers:
        counts = ", ".join(f"{name} {count}" for name, count in outliers.items())
        warnings.append(
            f"replaced one-sample spikes (glitches) by their neighbours' mean: {counts} samples "
            "(outliers.repair = false keeps them; the run record counts them as outliers_repaired)"
        )
    return warnings


def _gap_warnings(grid: Grid) -> list[str]:
    """A warning naming the gaps between recordings the grid left out (none: no warning)."""
    if not grid.gaps:
        return []
    longest = max(b - a for a, b in grid.gaps) / 1e9
    where = ", ".join(f"{a / 1e9:.6g}–{b / 1e9:.6g} s" for a, b in grid.gaps[:3])
    return [
        f"{len(grid.gaps)} gap(s) where a signal has no sample for over {GAP_S:g} s were left out "
        f"(the longest {longest:.3g} s = {longest / 86400:.3g} days; {where}"
        f"{' …' if len(grid.gaps) > 3 else ''}): the file holds more than one recording, each cut "
        "into its own episodes; import them one at a time if they are different cars or set-ups"
    ]


def _why_no_episode(source: Path, grid, cut, mapping: ImportMap) -> str:
    span = (grid.time_ns[-1] - grid.time_ns[0]) / 1e9 if len(grid.time_ns) else 0.0
    if span < mapping.episodes.min_duration:
        return (
            f"the whole recording in {source} spans {span:.3g} s with time.unit = {mapping.time.unit!r}, "
            f"less than one episode's episodes.min_duration {mapping.episodes.min_duration} s: is time.unit "
            "the unit of the time column (s, ms, us, ns)?"
        )
    lost = ", ".join(f"{count} {reason}" for reason, count in cut.lost.items())
    return (
        f"no episode of at least {mapping.episodes.min_duration} s survives in {source} (grid times "
        f"lost: {lost}); lower episodes.min_speed or episodes.min_duration, or raise align.max_staleness"
    )


def _checked_grid(
    source: Path, recording: Recording, mapping: ImportMap
) -> tuple[Grid, Cut, list[str], dict[str, int], int]:
    """The recording on its grid, cut into episodes, after every check that may refuse it; returns
    (grid, cut, warnings so far, glitches repaired per signal, the clock's shift [ns])."""
    range_warnings, out_of_range = check_ranges(recording.signals)
    shift = clock_from_zero(recording)
    signals, outliers = recording.signals, {}
    if mapping.outliers.repair:
        signals, outliers = repair_outliers(signals, mapping.outliers.threshold)
    grid = to_grid(signals, mapping)
    derive_velocities(grid, mapping.signals.velocity_frame, mapping.align.rate)
    cut = cut_episodes(grid, measured_speed(grid.values, mapping.signals.velocity_frame), mapping)
    if not cut.episodes:
        raise SourceError(out_of_range or _why_no_episode(source, grid, cut, mapping))
    try:
        with np.errstate(all="ignore"):  # a unit that explains an out-of-range signal names the fix first
            consistency = consistency_warnings(grid, cut, mapping)
    except UnitError:
        raise
    except SourceError:
        if out_of_range:  # the other checks read a signal out of any car's range: that is the news
            raise SourceError(out_of_range) from None
        raise
    if out_of_range:
        raise SourceError(out_of_range)
    warnings = recording.warnings + range_warnings + clock_warnings(recording.signals)
    warnings += rate_warnings(recording.signals, mapping.align.rate)
    warnings += value_warnings(recording.signals) + _repair_warnings(shift, outliers) + _gap_warnings(grid)
    return grid, cut, warnings + consistency, outliers, shift


def import_recording(
    kind: str, source: Path, mapping: ImportMap, out: Path, overwrite: bool = False, command: str = ""
) -> dict:
    """Import ``source`` (``csv`` or ``ros2``) into the lfbl log ``out``; returns a summary.

    Raises:
        ImportMapError, SourceError: the mapping does not fit the source; no episode survives.
    """
    began = time.perf_counter()
    check_mapping(mapping, kind)
    check_output(Path(out), overwrite)  # before the source is read
    recording = read_source(kind, Path(source), mapping)  # a source that is no file is refused first
    if Path(out).resolve() == Path(source).resolve():
        raise FileExistsError(f"--out {out} is the source itself: give another file name")
    return write_recording(recording, kind, source, mapping, out, overwrite, command, began)


def write_recording(
    recording: Recording,
    kind: str,
    source: Path,
    mapping: ImportMap,
    out: Path,
    overwrite: bool = False,
    command: str = "",
    began: float | None = None,
) -> dict:
    """Write ``recording`` (read from ``source``, a ``kind`` of source) as the lfbl log ``out``
    through ``mapping``: the import after its reader, for a recording made in code (a simulator's
    own states, beside the bag it recorded). Returns the import's summary."""
    began = time.perf_counter() if began is None else began
    model = BicycleParams(l_r=mapping.vehicle.l_r, l_f=mapping.vehicle.l_f)
    grid, cut, warnings, outliers, shift = _checked_grid(source, recording, mapping)
    dt = 1.0 / mapping.align.rate
    slices = [{n: v[a : b + 1] for n, v in grid.values.items()} for a, b in cut.episodes]
    accels, pedal_map = _accelerations(slices, mapping, model, dt)
    episodes = [episode_signals(s, a, mapping, model) for s, a in zip(slices, accels, strict=True)]
    batch = _batch(episodes, np.array([grid.time_ns[a] for a, _ in cut.episodes]), dt)
    warnings += pedal_warnings(pedal_map) if pedal_map is not None else []
    info = _run_info(kind, source, mapping, model, batch, pedal_map, command, warnings, shift)
    info.extra["outliers_repaired"] = json.dumps(outliers)
    with LogWriter(out, metadata={RUN_RECORD: info.to_metadata()}, overwrite=overwrite) as writer:
        writer.write(batch)
        for raw in recording.raw:
            writer.write_raw(raw.name, raw.time_ns, raw.values)
    return {
        "path": str(out),
        "samples": {name: len(s.time_ns) for name, s in recording.signals.items()},
        "grid": len(grid.time_ns),
        "episodes": batch.n_episodes,
        "steps": int(batch.length.sum()),
        "lost": cut.lost,
        "stale": grid.stale,
        "pedal_map": pedal_map.to_json() if pedal_map is not None else None,
        "outliers_repaired": outliers,
        "warnings": warnings,
        "seconds": time.perf_counter() - began,
    }
