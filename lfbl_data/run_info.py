"""What a log was recorded with: the typed ``lfbl.run`` metadata record.

Every collector writes one :class:`RunInfo`; every stage reads it back through ``Log.run`` instead of
parsing metadata strings itself, so a learner scores a correction with the controller settings and
input limits the log was actually recorded with, not with defaults.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields

from lfbl_data.errors import LfblError

RUN_RECORD = "lfbl.run"


class RunInfoError(LfblError, ValueError):
    """A log whose ``lfbl.run`` record is missing or unreadable."""


@dataclass(frozen=True)
class RunInfo:
    """The ``lfbl.run`` metadata record of a log.

    The parameter groups are plain ``{name: number}`` tables (``lfbl_data`` imports nothing of the
    collectors); ``collectors.BicycleParams(**info.model)`` and the like turn them back into configs.
    """

    plant_kind: str
    """``bicycle`` or ``carracing``"""
    command: str
    """the command that recorded the log"""
    policy: str
    """the exploration or driving policy"""
    seed: int
    """the run seed"""
    dt: float
    """the plant step [s]"""
    model: dict[str, float]
    """the nominal controller's model parameters (l_r, l_f, gains, drag)"""
    controller: dict[str, float] = field(default_factory=dict)
    """the linearizing controller's settings (speed_floor, beta_max); empty in logs before format 2"""
    limits: dict[str, float] = field(default_factory=dict)
    """the input limits u was clipped to (accel, slip_rate); empty in logs before format 2"""
    plant: dict[str, float] | None = None
    """the simulated plant's parameters (None for a plant that is not simulated here)"""
    config: str = ""
    """the collector's resolved config, as TOML"""
    correction: str = ""
    """the learned correction the controller ran with (a correction.json's text; empty: nominal)"""
    units: str = ""
    """the units the log's values are in (CarRacing's are its own, not SI); empty in logs before format 3"""
    extra: dict[str, str] = field(default_factory=dict)
    """collector-specific keys (CarRacing's hold_steps and geometry, a replay's controller name)"""

    def to_metadata(self) -> dict[str, str]:
        """The record as MCAP metadata (string → string)."""
        record = {
            **self.extra,
            "plant_kind": self.plant_kind,
            "command": self.command,
            "policy": self.policy,
            "seed": str(self.seed),
            "dt": repr(self.dt),
            "model": json.dumps(self.model),
            "controller": json.dumps(self.controller),
            "limits": json.dumps(self.limits),
            "config": self.config,
            "correction": self.correction,
        }
        if self.units:
            record["units"] = self.units
        if self.plant is not None:
            record["plant"] = json.dumps(self.plant)
        return record

    @classmethod
    def from_metadata(cls, record: dict[str, str]) -> RunInfo:
        """Parse the record; a missing or malformed key is a :class:`RunInfoError` naming it."""
        known = {f.name for f in fields(cls)} - {"extra"}

        def number(key: str, kind: type) -> float | int:
            try:
                return kind(record[key])
            except KeyError:
                raise RunInfoError(f"the log's {RUN_RECORD} metadata has no '{key}'") from None
            except ValueError:
                bad = record[key]
                raise RunInfoError(f"the log's {RUN_RECORD} '{key}' is not a number: {bad!r}") from None

        def table(key: str, default: dict | None = None) -> dict | None:
            if key not in record:
                if default is None and key == "model":
                    raise RunInfoError(f"the log's {RUN_RECORD} metadata has no '{key}'")
                return default
            try:
                value = json.loads(record[key])
            except ValueError:
                raise RunInfoError(f"the log's {RUN_RECORD} '{key}' is not JSON") from None
            if not isinstance(value, dict) or not all(isinstance(v, int | float) for v in value.values()):
                raise RunInfoError(f"the log's {RUN_RECORD} '{key}' is not a table of numbers")
            return value

        return cls(
            plant_kind=record.get("plant_kind", "unknown"),
            command=record.get("command", ""),
            policy=record.get("policy", ""),
            seed=int(number("seed", int)) if "seed" in record else 0,
            dt=float(number("dt", float)),
            model=table("model"),
            controller=table("controller", {}),
            limits=table("limits", {}),
            plant=table("plant", None) if "plant" in record else None,
            config=record.get("config", ""),
            correction=record.get("correction", ""),
            units=record.get("units", ""),
            extra={k: v for k, v in record.items() if k not in known},
        )
