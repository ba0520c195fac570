"""The plant kinds a log can come from, in one registry: what each is and how it is scored.

Every stage that depends on the plant (the fan-out collector, the learners' evaluation, the report)
asks :func:`plant_kind` instead of comparing ``log.plant_kind`` strings, so a new plant is one entry
here and its collector.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from lfbl_data.errors import LfblError


@dataclass(frozen=True)
class PlantKind:
    """One kind of plant."""

    name: str
    description: str
    evaluation: Literal["replay", "drive", "offline"]
    """how a learned correction is scored: ``replay`` held-out states and E1 on the simulated plant
    (whose parameters the log records); ``drive`` the stack on unseen tracks, with the offline scores
    beside it; ``offline`` the logged steps alone (held-out one-step loss and k-step prediction)"""
    collector: str | None = None
    """``module:function`` that records this plant (None: it is imported, not simulated)"""
    config: str | None = None
    """``module:Class`` of the collector's config"""
    units: str = "SI: lengths in m, time in s, angles in rad"
    """the units its logs' values are in (written into each log's ``lfbl.run`` record)"""

    @property
    def simulated(self) -> bool:
        """Whether held-out states can be replayed on this plant here."""
        return self.evaluation == "replay"

    def collect_function(self) -> Callable:
        return _load(self.collector, self.name)

    def config_class(self) -> type:
        return _load(self.config, self.name)


def _load(spec: str | None, kind: str):
    if spec is None:
        raise LfblError(f"the {kind} plant is not simulated here: import its logs with lfbl-import")
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


PLANTS: dict[str, PlantKind] = {
    kind.name: kind
    for kind in (
        PlantKind(
            "bicycle",
            "the dynamically extended kinematic bicycle, simulated here (RK4)",
            "replay",
            "collectors.collection.bicycle:collect_bicycle",
            "collectors.collection.bicycle:BicycleCollectConfig",
        ),
        PlantKind(
            "carracing",
            "gymnasium's CarRacing-v3 (Box2D), driven through the preprocessing net",
            "drive",
            "collectors.collection.carracing:collect_carracing",
            "collectors.collection.carracing:CarRacingCollectConfig",
            "CarRacing's own: lengths in its world units (not m; the road is 13.3 wide), speeds in "
            "units/s, time in s, angles in rad",
        ),
        PlantKind(
            "tyre",
            "CommonRoad's car with Pacejka tyres (single-track or multi-body model), simulated here and "
            "recorded as a real car's ROS 2 bags: lfbl-import makes them recorded logs",
            "offline",
            "collectors.recorded.tyre_drive:collect_tyre",
            "collectors.recorded.tyre_drive:TyreDrive",
        ),
        PlantKind(
            "recorded",
            "a real car's drive, imported by lfbl-import from a ROS 2 bag or a CSV",
            "offline",
            units="SI: lengths in m, time in s, angles in rad (the import's mapping converts the source)",
        ),
    )
}


class UnknownPlant(LfblError, ValueError):
    """A log of a plant kind this version does not know."""


def plant_kind(name: str) -> PlantKind:
    """The registry entry of ``name``.

    Raises:
        UnknownPlant: naming the known kinds.
    """
    try:
        return PLANTS[name]
    except KeyError:
        raise UnknownPlant(
            f"the log's plant kind is {name!r}; this lfbl knows {', '.join(PLANTS)} (a log without an "
            "lfbl.run record was not written by lfbl-collect or lfbl-import)"
        ) from None
