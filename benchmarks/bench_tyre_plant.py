"""The batched tyre models against CommonRoad's one-state functions, same run.

One RK4 step of 1 ms (``collectors.plants.single_track.SUBSTEP``) for a batch of cars, by
``rk4_step`` (the model compiled by numba into one loop over the batch) and by the library's
``vehicle_dynamics_std`` (the single-track drift model) or ``vehicle_dynamics_mb`` (the multi-body
model) called per car and per RK4 stage (the library's way: one state at a time in plain Python).
Prints each time and the ratio, and the largest difference between the two (the same function).

    python benchmarks/bench_tyre_plant.py [--model std|mb] [--batch 256] [--repeats 5]
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_of
from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std
from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

from collectors.plants import multi_body, single_track
from collectors.plants.single_track import SUBSTEP, car_params


def library_step(x: np.ndarray, u: np.ndarray, library, dt: float, dynamics) -> np.ndarray:
    def f(s: np.ndarray, ui: list) -> np.ndarray:
        return np.array(dynamics(s.tolist(), ui, library))

    out = np.empty_like(x)
    for i, (xi, ui) in enumerate(zip(x, u.tolist(), strict=True)):
        k1 = f(xi, ui)
        k2 = f(xi + dt / 2 * k1, ui)
        k3 = f(xi + dt / 2 * k2, ui)
        k4 = f(xi + dt * k3, ui)
        out[i] = xi + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    wheels = slice(7, 9) if x.shape[1] == len(single_track.STATE) else slice(23, 27)
    out[:, wheels] = np.maximum(out[:, wheels], 0.0)
    return out


def cars(model: str, n: int, p) -> tuple[np.ndarray, np.ndarray]:
    """``n`` cars at 5–40 m/s, steering a little, their wheels within 3 % of rolling, and inputs
    that brake and speed up."""
    rng = np.random.default_rng(0)
    v, steer = rng.uniform(5, 40, n), rng.uniform(-0.1, 0.1, n)
    zeros = np.zeros(n)
    u = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-6, 3, n)])
    if model == "std":
        rolling = v / p.R_w * rng.uniform(0.97, 1.03, (2, n))
        return np.column_stack([zeros, zeros, steer, v, zeros, zeros, zeros, *rolling]), u
    x = multi_body.initial_state(np.column_stack([zeros, zeros, steer, v, zeros, zeros, zeros]))
    x[:, 23:27] *= rng.uniform(0.97, 1.03, (n, 4))
    return x, u


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--vehicle", type=int, default=2, help="the library's parameter set (2: BMW 320i)")
    parser.add_argument(
        "--model", choices=["std", "mb"], default="std", help="single-track drift or multi-body"
    )
    args = parser.parse_args()
    p, library = car_params(args.vehicle), setup_vehicle_parameters(vehicle_id=args.vehicle)
    x, u = cars(args.model, args.batch, p)
    if args.model == "std":
        dynamics, ours_step = vehicle_dynamics_std, lambda: single_track.rk4_step(x, u, p, SUBSTEP)
    else:
        q = multi_body.body_params(args.vehicle)
        dynamics, ours_step = vehicle_dynamics_mb, lambda: multi_body.rk4_step(x, u, p, q, SUBSTEP)
    theirs = best_of(args.repeats, lambda: library_step(x, u, library, SUBSTEP, dynamics))
    ours = best_of(args.repeats * 20, ours_step)
    difference = np.abs(ours_step() - library_step(x, u, library, SUBSTEP, dynamics)).max()
    n, name = args.batch, dynamics.__name__
    print(f"one {SUBSTEP * 1e3:g} ms RK4 step of {n} cars (vehicle {args.vehicle}), best of {args.repeats}:")
    print(f"  {name + ', one state at a time':<42} {theirs * 1e3:9.2f} ms  (baseline)")
    print(f"  {'rk4_step, the batch compiled':<42} {ours * 1e3:9.3f} ms  {theirs / ours:6.0f}× faster")
    per_car = f"{theirs / n * 1e6:.0f} µs against {ours / n * 1e6:.2f} µs"
    print(f"  per car and step: {per_car}; largest difference {difference:.1e}")


if __name__ == "__main__":
    main()
