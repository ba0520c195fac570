"""Learning from a log larger than memory: a folder of logs (a fleet's season, a fan-out's parts)
read a file at a time.

A learner streams where the folder's files take more than a quarter of its memory setting
(``--memory``, 4 GB by default): the first pass reads every file once and keeps a Parquet copy of
each in a temporary folder (``TMPDIR``); each later pass reads the copies back, one file's frame at a
time. The held-out split is the same as in memory (the same episodes, by the same seed); the
held-out scores are computed on a seeded sample of the held-out episodes where all of them would not
fit the setting (``heldout_sample``), and said so in evaluation.json.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import polars as pl

from lfbl_data.folder import LogFiles
from lfbl_data.splits import heldout_episodes

MEMORY_GB = 4.0
"""The learners' default memory setting [GB]."""
FILE_SHARE = 0.25
"""A folder streams where its files take more than this share of the memory setting (a decoded
steps frame takes about 0.75× its file, and least squares held 7× the frame in memory)."""
SAC_SHARE = 0.04
"""The training steps offline SAC learns from take at most this share of the memory setting (as a
frame; SAC held 8× its frame at 10⁶ steps, in its transitions and the held-out replay), and its
held-out steps half :data:`HELDOUT_SHARE`."""
HELDOUT_SHARE = 0.05
"""The held-out steps a streamed learner keeps in memory to score take at most this share of the
memory setting (as a frame: about 150 bytes a step)."""
ROW_BYTES = 150
SAMPLE_ROWS = 1_000_000
"""A streamed fit keeps every k-th training step up to this many for its coverage and median."""


def streams(path: Path, memory_gb: float) -> bool:
    """Whether a learner reads ``path`` a file at a time: a folder whose files take more than
    :data:`FILE_SHARE` of ``memory_gb``. One file is always read whole (split a log larger than
    memory into files: ``lfbl-collect --file-episodes``)."""
    if not Path(path).is_dir():
        return False
    size = sum(f.stat().st_size for f in Path(path).glob("*.mcap*") if f.is_file())
    return size > FILE_SHARE * memory_gb * 1e9


def split(files: LogFiles, holdout: float, seed: int) -> tuple[set[int], set[int]]:
    """(training episodes, held-out episodes): the split :func:`learners.evaluate.split_episodes`
    draws from the same log in memory."""
    every = np.asarray(files.step_episodes)
    held = {int(e) for e in heldout_episodes(every, holdout, seed)}
    return {int(e) for e in every} - held, held


def heldout_sample(
    files: LogFiles, held: set[int], memory_gb: float, seed: int, share: float | None = None
) -> set[int]:
    """The held-out episodes a streamed learner scores on: all of them where their steps fit ``share``
    (default :data:`HELDOUT_SHARE`) of the memory setting, else a seeded random sample that does."""
    budget = int((HELDOUT_SHARE if share is None else share) * memory_gb * 1e9 / ROW_BYTES)
    share = min(1.0, budget / max(1, files.rows * len(held) / max(1, len(files.step_episodes))))
    if share >= 1.0:
        return held
    rng = np.random.default_rng(seed)
    chosen = rng.choice(sorted(held), size=max(1, int(share * len(held))), replace=False)
    return {int(e) for e in chosen}


def fitted_lstsq(config, files: LogFiles, memory_gb: float, progress: bool):
    """Least squares (a resolved :class:`~learners.lstsq.LstsqConfig`) a file at a time: a pass
    folding the training episodes into the problem, a second for the fit's statistics, the training
    states' coverage (every ``stride``-th step) and the held-out steps (a sample where they exceed the
    memory setting). Returns what :func:`learners.run_learner.run_lstsq` writes: the log of the
    held-out steps, those steps, the config, the correction, its statistics and its coverage."""
    from collectors.control.coverage import data_coverage
    from learners.evaluate import controller_of, model_of
    from learners.lstsq import FitStatistics, LstsqProblem

    began = time.perf_counter()
    train, held = split(files, config.holdout, config.split_seed)
    problem = LstsqProblem(model_of(files), files.run.dt, config, controller_of(files))
    for frame in files.frames(train, progress, "fitting"):
        problem.add(frame, files.episodes)
    correction = problem.solve()
    stride = max(1, problem.rows // SAMPLE_ROWS)
    stats, sample, scored = FitStatistics(problem, correction, stride), [], []
    scored_episodes = heldout_sample(files, held, memory_gb, config.split_seed)
    for frame in files.frames(train | scored_episodes, progress, "scoring"):
        is_held = frame["episode"].is_in(sorted(scored_episodes))
        training = frame.filter(~is_held)
        if training.height:
            stats.add(training, files.episodes)
            sample.append(training.gather_every(stride))
        scored.append(frame.filter(is_held))
    heldout = pl.concat(scored)
    fit = {"rows": problem.rows, "fit_seconds": time.perf_counter() - began, **stats.as_dict()}
    fit |= {"streamed_files": len(files.files), "heldout_scored_episodes": len(scored_episodes)}
    fit |= {"heldout_episodes_all": len(held)}
    coverage = data_coverage(pl.concat(sample)).to_json()
    return files.log(heldout), heldout, config, correction, fit, coverage


def direct_data(config, files: LogFiles, memory_gb: float, progress: bool, spool: Path):
    """The steps of a direct run (a resolved :class:`~learners.direct_model.DirectConfig`) a file at
    a time: the training steps into a file in ``spool`` (:class:`~learners.direct_model.DiskSteps`),
    the validation and held-out episodes split as in memory and kept in memory (seeded samples of
    them where they exceed the memory setting), the coverage from every k-th training step."""
    from collectors.control.coverage import data_coverage
    from learners.direct import DirectData
    from learners.direct_model import DiskSteps, feature_names, tensors

    train, held = split(files, config.holdout, config.split_seed)
    validation = {
        int(e) for e in heldout_episodes(np.asarray(sorted(train)), config.validation, config.seed + 1)
    }
    fit = train - validation
    scored_validation = heldout_sample(files, validation, memory_gb, config.seed + 1)
    scored = heldout_sample(files, held, memory_gb, config.split_seed)
    names = feature_names(config)
    store = DiskSteps(Path(spool) / "train.f64", len(names))
    stride = max(1, int(files.rows * (1 - config.holdout)) // SAMPLE_ROWS)
    kept: dict[str, list[pl.DataFrame]] = {"validation": [], "heldout": [], "sample": []}
    for frame in files.frames(fit | scored_validation | scored, progress, "preparing"):
        episode = frame["episode"]
        training = frame.filter(episode.is_in(sorted(fit)))
        if training.height:
            store.append(tensors(training, files.episodes, files.run.dt, names, config.target))
            kept["sample"].append(frame.filter(~episode.is_in(sorted(scored))).gather_every(stride))
        kept["validation"].append(frame.filter(episode.is_in(sorted(scored_validation))))
        kept["heldout"].append(frame.filter(episode.is_in(sorted(scored))))
    checked = tensors(pl.concat(kept["validation"]), files.episodes, files.run.dt, names, config.target)
    heldout = pl.concat(kept["heldout"])
    return DirectData(store.done(), checked, heldout, data_coverage(pl.concat(kept["sample"])))


def sac_split(config, files: LogFiles, memory_gb: float, progress: bool):
    """(log, (training steps, held-out steps)) for SAC (a :class:`~learners.sac_config.SACConfig`) on a
    folder larger than memory: the held-out split as in memory, and of the training episodes a seeded
    sample whose steps fit :data:`SAC_SHARE` of the memory setting (SAC's gradient steps draw a fixed
    number of transitions, 1.28 million at its defaults, whatever the log's size), in one pass."""
    train, held = split(files, config.holdout, config.split_seed)
    budget = int(SAC_SHARE * memory_gb * 1e9 / ROW_BYTES)
    per_episode = files.rows / max(1, len(files.step_episodes))
    chosen = sorted(train)
    if len(chosen) * per_episode > budget:
        rng = np.random.default_rng(config.seed)
        size = max(2, int(budget / per_episode))
        chosen = sorted(int(e) for e in rng.choice(chosen, size=size, replace=False))
        print(
            f"lfbl-learn sac: learning from {size:,} of the {len(train):,} training episodes (a seeded "
            f"sample that fits --memory {memory_gb:g}; SAC's steps draw a fixed number of transitions)",
            file=sys.stderr,
        )
    scored = heldout_sample(files, held, memory_gb, config.split_seed, HELDOUT_SHARE / 2)
    frames = list(files.frames(set(chosen) | scored, progress, "sampling"))
    steps = pl.concat(frames)
    is_held = pl.col("episode").is_in(sorted(scored))
    return files.log(steps), (steps.filter(~is_held), steps.filter(is_held))
