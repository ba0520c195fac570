"""What a correction file records of what it was fitted for, and the checks that a correction is
used on the plant and nominal model it corrects (``fitted_for``)."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path

from collectors.control.features import CorrectionFileError
from collectors.plants.bicycle import BicycleParams
from lfbl_data.errors import LfblWarning


def correction_path(path: str | Path) -> Path:
    """A correction file: ``path`` itself, or a learner folder's correction.json."""
    path = Path(path)
    return path / "correction.json" if path.is_dir() else path


def fit_record(plant: str, model: BicycleParams) -> dict:
    """What a correction file records of what it was fitted for (``fitted_for``): the plant kind and
    the nominal model whose law it corrects. A correction corrects one model's errors on one plant;
    used with another it adds the wrong terms."""
    return {"plant": plant, "model": dataclasses.asdict(model)}


def _records(path: Path) -> list[tuple[Path, dict]]:
    """(file, fitted_for) of a correction file, or of each member of an ensemble; files from before
    the record have none (nothing to check)."""
    path = correction_path(path)
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError):
        return []  # load_correction names the problem
    if not isinstance(spec, dict):
        return []
    if spec.get("kind") == "ensemble" and isinstance(spec.get("members"), list):
        return [r for m in spec["members"] if isinstance(m, str) for r in _records(path.parent / m)]
    record = spec.get("fitted_for")
    return [(path, record)] if isinstance(record, dict) else []


class UncheckedCorrectionWarning(LfblWarning):
    """A correction file without the record of what it was fitted for."""


def _unrecorded(path: Path) -> list[Path]:
    """The correction files (an ensemble's members) that hold no fitted_for record."""
    path = correction_path(path)
    try:
        spec = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    if not isinstance(spec, dict):
        return []
    if spec.get("kind") == "ensemble" and isinstance(spec.get("members"), list):
        return [f for m in spec["members"] if isinstance(m, str) for f in _unrecorded(path.parent / m)]
    return [] if isinstance(spec.get("fitted_for"), dict) else [path]


def _model_changes(record: dict, model: BicycleParams) -> list[str]:
    fitted = record.get("model") if isinstance(record.get("model"), dict) else {}
    here = dataclasses.asdict(model)
    return [
        f"{k} {fitted.get(k)} (here {here[k]})"
        for k in here
        if not (isinstance(fitted.get(k), int | float) and math.isclose(fitted[k], here[k], rel_tol=1e-9))
    ]


def check_fit(path: str | Path, plant: str, model: BicycleParams) -> None:
    """Refuse a correction (or an ensemble member) fitted for another plant kind or nominal model.

    Raises:
        CorrectionFileError: naming what differs and what to do.
    """
    for file in _unrecorded(Path(path)):
        warnings.warn(
            f"the correction '{file}' records no fitted_for (an older lfbl wrote it, or it was edited): the "
            "plant and nominal model it was fitted for cannot be checked against this one's; refit it to "
            "have them checked",
            UncheckedCorrectionWarning,
            stacklevel=2,
        )
    for file, record in _records(Path(path)):
        if record.get("plant") != plant:
            raise CorrectionFileError(
                f"the correction '{file}' was fitted on a {record.get('plant')} log, and this is the {plant} "
                f"plant: it corrects another plant's errors; learn one from a {plant} log"
            )
        if changes := _model_changes(record, model):
            raise CorrectionFileError(
                f"the correction '{file}' was fitted for another nominal model ({', '.join(changes)}): it "
                "corrects that model's errors, not this one's; use the model it was fitted for (--set "
                "model.KEY=VALUE), or learn a correction from a log recorded with this model"
            )


def check_same_fit(paths: list[Path]) -> None:
    """Refuse ensemble members fitted for different plants or nominal models (their mean corrects
    none of them)."""
    records = [r for p in paths for r in _records(p)]
    for file, record in records[1:]:
        first, base = records[0]
        try:
            model = BicycleParams(**base["model"])
        except (KeyError, TypeError):
            model = None
        if record.get("plant") != base.get("plant") or model is None or _model_changes(record, model):
            raise CorrectionFileError(
                f"the members '{first}' and '{file}' were fitted for different plants or nominal models: an "
                "ensemble averages corrections of one model; give members learned from logs of one model"
            )
