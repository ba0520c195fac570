"""The car with real tyres as a drive sees it, whichever of CommonRoad's models moves it: the
single-track drift model (:mod:`collectors.plants.single_track`, 9 states) or the multi-body model
(:mod:`collectors.plants.multi_body`, 29 states). A drive starts cars, steps them, and reads what a
car's sensors see: the centre of gravity's planar motion and its acceleration in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from collectors.plants import multi_body, single_track
from collectors.plants.single_track import CarParams, car_params

MODELS = {"std": "single-track model", "mb": "multi-body model"}
"""the models a tyre car can be moved by, by name"""


@dataclass(frozen=True)
class TyreCar:
    model: Literal["std", "mb"]
    vehicle: int
    params: CarParams
    body: multi_body.BodyParams | None
    """the multi-body model's further numbers (None: the single-track model)"""

    @classmethod
    def of(cls, model: str = "std", vehicle: int = 2) -> TyreCar:
        if model not in MODELS:
            raise ValueError(f"the tyre car's model is one of {', '.join(MODELS)}, not {model!r}")
        body = multi_body.body_params(vehicle) if model == "mb" else None
        return cls(model, vehicle, car_params(vehicle), body)  # type: ignore[arg-type]

    @property
    def width(self) -> int:
        return len(single_track.STATE if self.model == "std" else multi_body.STATE)

    def start(self, speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Cars at the origin going straight at ``speed`` [m/s] along ``heading`` [rad]."""
        zeros = np.zeros(len(speed))
        return self.from_planar(np.column_stack([zeros, zeros, zeros, speed, heading, zeros, zeros]))

    def from_planar(self, start: np.ndarray) -> np.ndarray:
        """States from rows of (x, y, δ, V, ψ, ψ̇, β) (the library's initial-state vector): wheels
        rolling, and, multi-body, the suspension at rest under the car's weight (``init_mb``)."""
        if self.model == "mb":
            return multi_body.initial_state(start, self.vehicle)
        rolling = start[:, 3:4] / self.params.R_w
        return np.column_stack([start, rolling, rolling])

    def step(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        if self.model == "std":
            return single_track.step(x, u, self.params, dt)
        return multi_body.step(x, u, self.params, self.body, dt)

    def planar(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The centre of gravity's position (x, y) [m], yaw ψ [rad], speed V [m/s], slip angle β
        [rad] and yaw rate r [rad/s] of states (…, width)."""
        if self.model == "std":
            return {"x": x[..., 0], "y": x[..., 1], "psi": x[..., 4], "v": x[..., 3], "beta": x[..., 6],
                    "r": x[..., 5]}  # fmt: skip
        v_x, v_y = x[..., 3], x[..., 10]
        return {"x": x[..., 0], "y": x[..., 1], "psi": x[..., 4], "v": np.hypot(v_x, v_y),
                "beta": np.arctan2(v_y, v_x), "r": x[..., 5]}  # fmt: skip

    def body_acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The centre of gravity's acceleration in the body frame (forward, left) [m/s²] under inputs
        ``u`` (multi-body: the sprung mass's, without gravity's share under roll and pitch)."""
        if self.model == "std":
            return single_track.body_acceleration(x, u, self.params)
        rates = multi_body.derivative(x, u, self.params, self.body)
        r = x[:, 5]
        return np.column_stack([rates[:, 3] - r * x[:, 10], rates[:, 10] + r * x[:, 3]])
