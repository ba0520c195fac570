"""Fan a collection out over worker processes: each worker records its own MCAP file.

A run's episodes are split into contiguous shares, one file each (``part-000.mcap``, …); episode e
draws from the same seed whichever file it lands in, and the files number their episodes across the
run, so ``read_log(folder)`` gives the same episodes as a single-file collection. ``vary`` adds plant
(or any other) settings: one subfolder per combination, named by its settings, each read as one log.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import multiprocessing
import queue
import sys
import time
import tomllib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from collectors.collection.cluster import ray_session
from collectors.plants.registry import plant_kind
from lfbl_data.config import ConfigError, as_override, load_config
from lfbl_data.errors import LfblError, first_line
from lfbl_data.files import check_output


class CollectionFailed(LfblError):
    """A worker's share raised; the other shares were still recorded."""


@dataclass(frozen=True)
class CollectJob:
    """One worker's share: the collector, its settings and the episodes first … first+count−1."""

    kind: str
    """bicycle or carracing"""
    config_file: str | None
    overrides: tuple[str, ...]
    out: Path
    first: int
    count: int
    overwrite: bool = False
    """replace an existing file at ``out``"""


def parse_vary(items: list[str]) -> dict[str, list]:
    """``KEY=[v1, v2]`` strings (TOML values) → {key: values}."""
    vary: dict[str, list] = {}
    for item in items:
        key, sep, text = item.partition("=")
        try:
            values = tomllib.loads(f"v = {text}")["v"] if sep else None
        except (tomllib.TOMLDecodeError, RecursionError):
            values = None
        if not isinstance(values, list) or not values:
            raise ConfigError(
                f"--vary '{item[:60]}' is not KEY=[VALUE, ...], e.g. --vary plant.l_r=[0.8,1.2]"
            )
        if key.strip() in vary:  # the first list would silently lose to the second
            raise ConfigError(
                f"--vary {key.strip()} is given twice: give all its values in one list, e.g. "
                f"--vary {key.strip()}=[0.8,1.0,1.2]"
            )
        vary[key.strip()] = values
    return vary


def plan_jobs(
    kind: str,
    config_cls: type,
    config_file: str | None,
    overrides: list[str],
    vary: dict[str, list],
    workers: int,
    out: Path,
    overwrite: bool = False,
    file_episodes: int | None = None,
) -> list[CollectJob]:
    """Split the run into ``workers`` shares per setting (one setting unless ``vary`` names some), or
    more where a share would hold more than ``file_episodes`` episodes (each share is one file).
    Every share's output is checked here, before any worker starts (no half-made folder of files)."""
    settings = [dict(zip(vary, values, strict=True)) for values in itertools.product(*vary.values())]
    jobs = []
    for setting in settings:
        extra = [as_override(k, v) for k, v in setting.items()]
        config = load_config(config_cls, config_file, [*overrides, *extra])  # refuse bad settings up front
        folder = out / ",".join(f"{k}={v}" for k, v in setting.items()) if setting else out
        shares = max(1, min(config.episodes, workers // len(settings) or 1))
        if file_episodes is not None:
            shares = max(shares, -(-config.episodes // file_episodes))
        bounds = [round(i * config.episodes / shares) for i in range(shares + 1)]
        for i, (first, last) in enumerate(itertools.pairwise(bounds)):
            path = folder / f"part-{i:0{max(3, len(str(shares - 1)))}d}.mcap"
            check_output(path, overwrite)
            jobs.append(
                CollectJob(kind, config_file, (*overrides, *extra), path, first, last - first, overwrite)
            )
    return jobs


def run_job(job: CollectJob, episodes_done: queue.Queue | None = None) -> dict:
    """Record one share (in a worker process), putting a 1 on ``episodes_done`` per episode."""
    share = {"progress": False, "first": job.first, "count": job.count, "overwrite": job.overwrite}
    if episodes_done is not None:
        share["on_episode"] = lambda: episodes_done.put(1)
    kind = plant_kind(job.kind)
    config = load_config(kind.config_class(), job.config_file, list(job.overrides))
    return kind.collect_function()(config, job.out, **share)


def run_jobs(
    jobs: list[CollectJob], workers: int, out: Path, progress: bool = True, engine: str = "local"
) -> dict:
    """Run the shares on ``workers`` processes (``engine`` local) or as Ray tasks of one CPU each
    (``ray``: a local Ray instance, or the cluster at ``RAY_ADDRESS``); return the totals. A share
    that fails raises after the others finish (its ``.part`` file keeps every episode it completed)."""
    began = time.perf_counter()
    run = _run_on_ray if engine == "ray" else _run_on_processes
    with tqdm(total=sum(j.count for j in jobs), unit="episode", disable=not progress, file=sys.stderr) as bar:
        summaries, errors = run(jobs, workers, bar)
    if errors:
        raise CollectionFailed("collection failed in " + "; ".join(errors))
    return {
        "path": str(out),
        "files": len(summaries),
        "episodes": sum(s["episodes"] for s in summaries),
        "steps": sum(s["steps"] for s in summaries),
        "seconds": time.perf_counter() - began,
    }


def _run_on_processes(jobs: list[CollectJob], workers: int, bar: tqdm) -> tuple[list[dict], list[str]]:
    """The shares on a pool of spawned processes, each finished episode ticking ``bar``."""
    summaries, errors = [], []
    progress = not bar.disable
    context = multiprocessing.get_context("spawn")  # no forked torch/Box2D state in the workers
    with contextlib.ExitStack() as stack:
        # Workers report each finished episode on a queue the Manager serves, for the progress bar.
        episodes_done = stack.enter_context(context.Manager()).Queue() if progress else None
        pool = stack.enter_context(ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context))
        futures = {pool.submit(run_job, job, episodes_done): job for job in jobs}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            while episodes_done is not None and not episodes_done.empty():
                bar.update(episodes_done.get())
            for future in finished:
                try:
                    summaries.append(future.result())
                except Exception as err:  # the other shares still finish
                    errors.append(f"{futures[future].out}: {err}")
    return summaries, errors


def _run_on_ray(jobs: list[CollectJob], workers: int, bar: tqdm) -> tuple[list[dict], list[str]]:
    """The shares as Ray tasks of one CPU each, ``bar`` ticking per finished share. Paths are made
    absolute first: a cluster's workers do not start in this folder."""
    summaries, errors = [], []
    with ray_session(workers) as ray:
        task = ray.remote(num_cpus=1)(run_job)
        absolute = [
            dataclasses.replace(
                job,
                out=job.out.resolve(),
                config_file=None if job.config_file is None else str(Path(job.config_file).resolve()),
            )
            for job in jobs
        ]
        refs = {task.remote(job): job for job in absolute}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    summary = ray.get(ref)
                except Exception as err:  # the other shares still finish
                    errors.append(f"{refs[ref].out}: {first_line(getattr(err, 'cause', None) or err)}")
                    continue
                summaries.append(summary)
                bar.update(summary["episodes"])
    return summaries, errors
