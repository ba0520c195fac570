"""One d3rlpy SAC update with 1 and 2 torch threads, with the second core idle and busy.

Why ``lfbl-learn`` uses one torch thread by default: torch's default (one thread per core) waits on
a core that other work holds. A busy core is a separate process spinning in Python. Each figure is
the best of three timed runs of ``--updates`` updates on random transitions (the default 256×256
networks, batch 256, 8 observation features, 2 actions); the baseline is one thread, idle core.

    python benchmarks/bench_threads.py [--updates 200]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os

import numpy as np
import torch
from timing import best_of

from learners.buffer import TransitionBuffer
from learners.sac_config import SACConfig, make_algo

FEATURES, ACTIONS, ROWS = 8, 2, 20_000


def _spin(stop) -> None:  # the other work: one core kept busy
    while not stop.is_set():
        sum(range(10_000))


def update_seconds(threads: int, updates: int) -> float:
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    buffer = TransitionBuffer.from_arrays(
        {
            "observations": rng.normal(size=(ROWS, FEATURES)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(ROWS, ACTIONS)).astype(np.float32),
            "rewards": rng.normal(size=(ROWS, 1)).astype(np.float32),
            "next_observations": rng.normal(size=(ROWS, FEATURES)).astype(np.float32),
            "terminals": np.zeros((ROWS, 1), dtype=np.float32),
        }
    )
    algo = make_algo(SACConfig(), np.zeros(FEATURES), np.ones(FEATURES))
    algo.create_impl((FEATURES,), ACTIONS)
    batches = [buffer.sample(256) for _ in range(updates)]

    def run() -> None:
        for batch in batches:
            algo.update(batch)

    return best_of(3, run) / updates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200)
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores; ms per SAC update (batch 256, {SACConfig().hidden_units} hidden units)")
    rows = []
    for busy in (False, True):
        stop = multiprocessing.Event()
        spinner = multiprocessing.Process(target=_spin, args=(stop,)) if busy else None
        if spinner:
            spinner.start()
        try:
            for threads in (1, 2):
                rows.append((busy, threads, update_seconds(threads, args.updates)))
        finally:
            if spinner:
                stop.set()
                spinner.join()
    base = rows[0][2]
    for busy, threads, seconds in rows:
        label = f"{threads} thread{'s' if threads > 1 else ''}, second core {'busy' if busy else 'idle'}"
        note = " (baseline)" if (busy, threads) == (False, 1) else ""
        print(f"  {label:<32} {1000 * seconds:7.2f} ms   {seconds / base:5.2f}× the baseline{note}")


if __name__ == "__main__":
    main()
