"""Planner solve times for N = 250 (E1), beside the closed-form minimum-energy solve in the same run.

- closed form (baseline): the unconstrained minimum-energy plan from the controllability Gramian;
- first solve: a new Planner builds the QP (Clarabel's matrices and cones), then Clarabel solves it;
- re-solve: the same QP with a new start and goal (only the vectors q and b are updated);
- bounded re-solve: with ‖v‖_∞ ≤ v_max active, new start each time.
- friction-circle re-solve: with ‖v‖₂ ≤ v_max active (one second-order cone per step).

    python benchmarks/bench_planner.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from collectors.control.planner import Planner, PlannerConfig, minimum_energy_plan

START = np.array([0.0, 0.0, 0.0, 1.0])
GOAL = np.array([5.0, 0.0, 5.0, 0.0])


def median_ms(fn, repeats: int) -> float:
    times = []
    for i in range(repeats):
        began = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - began)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    starts = START + 0.1 * rng.normal(size=(args.repeats, 4))

    closed = median_ms(lambda i: minimum_energy_plan(starts[i], GOAL, 250, 0.02), args.repeats)
    first = median_ms(lambda i: Planner().plan(starts[i], GOAL), 5)
    planner = Planner()
    planner.plan(START, GOAL)
    resolve = median_ms(lambda i: planner.plan(starts[i], GOAL + 0.01 * i), args.repeats)
    bounded = Planner(PlannerConfig(v_max=1.1))
    bounded.plan(START, GOAL)
    bounded_resolve = median_ms(lambda i: bounded.plan(starts[i], GOAL), args.repeats)
    circle = Planner(PlannerConfig(v_max=1.3, v_norm="2"))
    circle.plan(START, GOAL)
    circle_resolve = median_ms(lambda i: circle.plan(starts[i], GOAL), args.repeats)

    print("planner, N = 250 steps, median wall time per plan")
    for name, ms in [
        ("closed-form minimum energy (baseline)", closed),
        ("first solve (build + compile + solve)", first),
        ("re-solve, unbounded", resolve),
        ("re-solve, ‖v‖∞ ≤ 1.1 active", bounded_resolve),
        ("re-solve, ‖v‖₂ ≤ 1.3 active (250 cones)", circle_resolve),
    ]:
        print(f"  {name:<40} {ms:8.2f} ms   {ms / closed:6.1f}× baseline")


if __name__ == "__main__":
    main()
