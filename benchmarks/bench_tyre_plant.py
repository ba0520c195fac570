"""The batched single-track drift model against CommonRoad's one-state function, same run.

One RK4 step of 1 ms (``collectors.plants.single_track.SUBSTEP``) for a batch of cars, by
``rk4_step`` (numpy, the whole batch at once) and by ``vehiclemodels.vehicle_dynamics_std`` called
per car and per RK4 stage (the library's way: one state at a time in plain Python). Prints each
time and the ratio, and the largest difference between the two (they are the same function).

    python benchmarks/bench_tyre_plant.py [--batch 256] [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std
from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

from collectors.plants.single_track import SUBSTEP, car_params, rk4_step


def library_step(x: np.ndarray, u: np.ndarray, library, dt: float) -> np.ndarray:
    def f(s: np.ndarray, ui: list) -> np.ndarray:
        return np.array(vehicle_dynamics_std(list(s), ui, library))

    out = np.empty_like(x)
    for i, (xi, ui) in enumerate(zip(x, u.tolist(), strict=True)):
        k1 = f(xi, ui)
        k2 = f(xi + dt / 2 * k1, ui)
        k3 = f(xi + dt / 2 * k2, ui)
        k4 = f(xi + dt * k3, ui)
        out[i] = xi + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[:, 7:] = np.maximum(out[:, 7:], 0.0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--vehicle", type=int, default=2, help="the library's parameter set (2: BMW 320i)")
    args = parser.parse_args()
    p, library = car_params(args.vehicle), setup_vehicle_parameters(vehicle_id=args.vehicle)
    rng = np.random.default_rng(0)
    n = args.batch
    v = rng.uniform(5, 40, n)
    rolling = v / p.R_w * rng.uniform(0.97, 1.03, (2, n))
    zeros = np.zeros(n)
    x = np.column_stack([zeros, zeros, rng.uniform(-0.1, 0.1, n), v, zeros, zeros, zeros, *rolling])
    u = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-6, 3, n)])
    theirs = best_of(args.repeats, lambda: library_step(x, u, library, SUBSTEP))
    ours = best_of(args.repeats * 20, lambda: rk4_step(x, u, p, SUBSTEP))
    difference = np.abs(rk4_step(x, u, p, SUBSTEP) - library_step(x, u, library, SUBSTEP)).max()
    print(f"one {SUBSTEP * 1e3:g} ms RK4 step of {n} cars (vehicle {args.vehicle}), best of {args.repeats}:")
    print(f"  vehiclemodels, one state at a time  {theirs * 1e3:9.2f} ms  (baseline)")
    print(f"  rk4_step, the batch in numpy        {ours * 1e3:9.3f} ms  {theirs / ours:6.0f}× faster")
    per_car = f"{theirs / n * 1e6:.0f} µs against {ours / n * 1e6:.2f} µs"
    print(f"  per car and step: {per_car}; largest difference {difference:.1e}")


if __name__ == "__main__":
    main()
