"""The preprocessing network (the paper's §III-C, E2): from a desired acceleration and the speed to
CarRacing's (gas, brake).

Data: the holds of a ``lfbl-collect carracing --policy hold-random`` log (:func:`lfbl_data.holds.
hold_samples`): each hold's measured acceleration and starting speed are the input, its held command
the target. Holds with a wheel off the road (grass has other friction) and holds at rest with the
brake on (the car cannot slow down further, so the command is not identifiable) are left out.

Net: the paper's shape, one hidden layer of 200 LeakyReLU units, Adam, MSE, with one change: it
outputs a single pedal p = tanh(·) ∈ (−1, 1) and gas = max(p, 0), brake = max(−p, 0). So the outputs
always lie in [0, 1] and gas and brake are never pressed together (the collector draws commands the
same way), where two free outputs would need a penalty to stay apart.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import polars as pl
import torch
from torch import nn

from collectors.plants.carracing import GEOMETRY, StateCarRacing, car_state
from learners.export import export_onnx, export_program
from lfbl_data import Log
from lfbl_data.config import Domain
from lfbl_data.errors import LfblError
from lfbl_data.files import naming, write_text
from lfbl_data.holds import hold_samples


@dataclass(frozen=True)
class PreprocessConfig:
    """``lfbl-learn preprocess``: the net and its training."""

    hidden: Annotated[int, Domain(ge=1, le=100_000)] = 200
    """hidden units (one layer, LeakyReLU)"""
    epochs: Annotated[int, Domain(ge=1, le=1_000_000)] = 400
    """passes over the training holds"""
    batch_size: Annotated[int, Domain(ge=1, le=1_000_000)] = 256
    learning_rate: Annotated[float, Domain(gt=0, le=1)] = 1e-3
    holdout: Annotated[float, Domain(gt=0, lt=1)] = 0.2
    """fraction of holds held out"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0


class PedalNet(nn.Module):
    """(desired acceleration, speed) → (gas, brake) through one pedal; inputs standardized inside."""

    def __init__(self, hidden: int, mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        self.body = nn.Sequential(nn.Linear(2, hidden), nn.LeakyReLU(), nn.Linear(hidden, 1))

    def pedal(self, inputs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body((inputs - self.mean) / self.std)).squeeze(-1)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        p = self.pedal(inputs)
        return torch.stack([torch.relu(p), torch.relu(-p)], dim=-1)


def training_samples(log: Log) -> pl.DataFrame:
    hold_steps = int(log.run.extra.get("hold_steps", 10))
    holds = hold_samples(log.steps, log.episodes, hold_steps, log.dt)
    stopped_braking = (pl.col("speed") < 0.5) & (pl.col("command.brake") > 0)
    return holds.filter((pl.col("on_road") == 1.0) & pl.col("held") & ~stopped_braking)


MIN_HOLDS = 50
"""Holds the net is fitted on at the least (``make e2`` records over 5,000)."""


def check_distinct_logs(paths: list[Path]) -> None:
    """Refuse a log given twice: its holds would be both trained on and held out.

    Raises:
        LfblError: naming the log.
    """
    resolved = [Path(p).resolve() for p in paths]
    if twice := next((p for p in paths if resolved.count(Path(p).resolve()) > 1), None):
        raise LfblError(
            f"{twice} is given twice in --log: its holds would be both trained on and held out, so the "
            "held-out error would flatter the net; give each log once"
        )


def check_samples(samples: pl.DataFrame) -> None:
    """Refuse holds too few, or too alike, to fit and hold out from (their standardization would be NaN).

    Raises:
        LfblError: fewer than ``MIN_HOLDS`` holds, or an input that never varies.
    """
    if samples.height < MIN_HOLDS:
        raise LfblError(
            f"the log holds {samples.height} usable holds (a command held throughout, on the road, not "
            f"braking at a stop); the preprocessing net needs at least {MIN_HOLDS}: collect more "
            "hold-random episodes (make e2 records 5,000+), or stack episodes with --set pedal_holds=0.3"
        )
    for name in ("accel", "speed"):
        if float(samples[name].std()) == 0.0:
            raise LfblError(f"the holds' {name} never varies: collect with exploration that varies it")


def fit_preprocess(samples: pl.DataFrame, config: PreprocessConfig, out: Path) -> tuple[PedalNet, dict]:
    """Train on a seeded split of ``samples``; write metrics.csv (the learning curve), model.pt2 and
    model.onnx."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    inputs = samples.select("accel", "speed").to_numpy().astype(np.float32)
    targets = (samples["command.gas"] - samples["command.brake"]).to_numpy().astype(np.float32)
    order = rng.permutation(len(inputs))
    n_held = max(1, round(config.holdout * len(inputs)))
    held, train = order[:n_held], order[n_held:]
    x = torch.as_tensor(inputs)
    p = torch.as_tensor(targets)
    net = PedalNet(config.hidden, x[train].mean(0), x[train].std(0))
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    out.mkdir(parents=True, exist_ok=True)
    constant = float(((p[held] - p[train].mean()) ** 2).mean())  # the best constant predictor's MSE
    began = time.perf_counter()
    with naming(out / "metrics.csv"), open(out / "metrics.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["epoch", "wall_seconds", "train_mse", "heldout_mse", "constant_mse"])
        for epoch in range(1, config.epochs + 1):
            shuffled = train[rng.permutation(len(train))]
            for start in range(0, len(shuffled), config.batch_size):
                batch = shuffled[start : start + config.batch_size]
                loss = ((net.pedal(x[batch]) - p[batch]) ** 2).mean()
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"the preprocessing loss became {loss.item()} in epoch {epoch}")
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            with torch.no_grad():
                train_mse = float(((net.pedal(x[train]) - p[train]) ** 2).mean())
                held_mse = float(((net.pedal(x[held]) - p[held]) ** 2).mean())
            writer.writerow([epoch, round(time.perf_counter() - began, 3), train_mse, held_mse, constant])
    export_program(net, 2, out / "model.pt2")
    export_onnx(net, 2, out / "model.onnx")
    stats = {
        "train_holds": len(train),
        "heldout_holds": len(held),
        "heldout_mse": held_mse,
        "heldout_rmse": held_mse**0.5,
        "constant_mse": constant,
        "seconds": time.perf_counter() - began,
    }
    return net, stats


def track_acceleration(
    net: PedalNet, profile: np.ndarray, hold_steps: int = 10, seed: int = 0
) -> pl.DataFrame:
    """Closed-loop check on a straight: for each desired acceleration in ``profile`` (one per hold),
    command net(a, V) for a hold and measure the acceleration achieved (speed difference per
    second). Rows: hold, desired, achieved, speed, gas, brake."""
    env = StateCarRacing()
    env.reset(seed=seed)
    rows = []
    for i, desired in enumerate(profile):
        x, _, _ = car_state(env)
        with torch.no_grad():
            gas, brake = net(torch.tensor([[desired, x[3]]], dtype=torch.float32))[0].tolist()
        for _ in range(hold_steps):
            env.step(np.array([0.0, gas, brake], dtype=np.float32))
        after, _, _ = car_state(env)
        achieved = (after[3] - x[3]) / (hold_steps * GEOMETRY.dt)
        rows.append(
            {
                "hold": i,
                "desired": float(desired),
                "achieved": achieved,
                "speed": x[3],
                "gas": gas,
                "brake": brake,
            }
        )
    env.close()
    return pl.DataFrame(rows)


TEST_PROFILE = np.concatenate(
    [np.full(5, 20.0), np.full(5, 5.0), np.full(5, -10.0), np.full(5, 10.0), np.full(5, -20.0)]
)
"""The closed-loop check's desired accelerations, one per hold of 0.2 s [Box2D units/s²]."""


def write_results(out: Path, stats: dict, tracking: pl.DataFrame) -> dict:
    with naming(out / "tracking.csv"):
        tracking.write_csv(out / "tracking.csv")
    error = (tracking["achieved"] - tracking["desired"]).to_numpy()
    results = {
        **stats,
        "tracking_rmse": float(np.sqrt(np.mean(error**2))),
        "tracking_mean_abs_error": float(np.mean(np.abs(error))),
        "warnings": [],
    }
    if not stats["heldout_mse"] < stats["constant_mse"]:
        results["warnings"].append(
            f"the pedal net predicts the held-out holds no better than a constant (RMSE "
            f"{stats['heldout_mse'] ** 0.5:.4g} against {stats['constant_mse'] ** 0.5:.4g}): it learned "
            "nothing the stack can use; lower learning_rate or train longer (epochs), and check the holds"
        )
    write_text(out / "evaluation.json", json.dumps(results, indent=2))
    return results
