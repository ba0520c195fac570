"""The preprocessing net as the stack loads it: (desired acceleration, speed) → (gas, brake), checked."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from collectors.control.corrections import load_policy
from lfbl_data.errors import LfblError, first_line


class PedalMapError(LfblError):
    """The preprocessing net's file is missing or is not a (a, V) → (gas, brake) model."""


def load_pedal_map(path: str | Path) -> Callable[[np.ndarray], np.ndarray]:
    """The preprocessing net at ``path`` (``model.pt2``, ``model.onnx`` or their folder, which means
    ``model.pt2``, or an older lfbl's TorchScript ``model.pt``) as a numpy function: rows of (desired
    acceleration, speed) → rows of (gas, brake)."""
    path = Path(path)
    if path.is_dir():
        legacy = path / "model.pt"
        path = legacy if legacy.is_file() and not (path / "model.pt2").is_file() else path / "model.pt2"
    if not path.is_file():
        raise PedalMapError(
            f"preprocessing net '{path}' does not exist: train one with 'lfbl-learn preprocess' (make e2) "
            "and pass its model.pt2 or model.onnx (or folder)"
        )
    probe = PEDAL_PROBE.astype(np.float32)
    try:
        net = load_policy(path)
        out = np.asarray(net(probe), dtype=float)
    except Exception as err:  # torch and onnxruntime raise many kinds for a file that is not a net
        first = first_line(err)
        raise PedalMapError(
            f"'{path}' is not a preprocessing net from lfbl-learn preprocess ({first})"
        ) from None
    if out.shape != (len(probe), 2):
        raise PedalMapError(
            f"'{path}' maps (acceleration, speed) to shape {out.shape[1:]}, not (gas, brake): it is not a "
            "preprocessing net from lfbl-learn preprocess"
        )
    if not np.isfinite(out).all():
        accel, speed = probe[~np.isfinite(out).all(axis=1)][0]
        raise PedalMapError(
            f"the preprocessing net '{path}' gives NaN or inf pedals (first at acceleration {accel:g}, speed "
            f"{speed:g} units): the file is damaged or its training diverged; train it again with "
            "lfbl-learn preprocess"
        )
    return net


PEDAL_PROBE = np.stack(np.meshgrid(np.linspace(-400, 400, 21), np.linspace(0, 150, 16)), -1).reshape(-1, 2)
"""(acceleration, speed) rows a pedal net is checked on when loaded: past every acceleration the
stack asks for and every speed CarRacing reaches, in its own units."""
