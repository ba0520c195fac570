"""Learned corrections as files: the loader behind ``--controller PATH``.

A learner writes ``correction.json``; this module turns it back into the controller's hook without
any learner code:

- ``{"kind": "structured-linear", "features": [...], "offset": [[...], [...]], "gain": [[[...]]]}``:
  Δβ(x) = W_β φ(x) (W_β: 2 × F) and Δα(x) = W_α φ(x) (W_α: 2 × 2 × F), the least-squares form;
- ``{"kind": "residual-policy", "features": [...], "policy": "policy.pt2", "action_scale": [...]}``:
  Δu(x, v) = action_scale ⊙ π(φ(x, v)) with π a SAC actor's mean action, a torch.export program or
  (``"policy": "policy.onnx"``, as ``correction-onnx.json`` names it) an ONNX file run on onnxruntime;
- ``{"kind": "structured-policy", ...}``: (Δβ, Δα) = action_scale ⊙ π(φ(x)), six numbers.

Features are written by name, so the file says exactly what the coefficients multiply. On CarRacing
the state the features see may carry the actuators' lag after the model's five numbers
(:data:`collectors.plants.carracing.LAG_STATE`): the stack passes it, and :func:`correction_state` reads it
back from a log, so a correction may use ``prev_gas``, ``wheel_angle_lag`` and the like.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from collectors.control.controller import (
    ControllerConfig,
    LinearizingController,
    ResidualCorrection,
    StructuredCorrection,
)
from collectors.control.coverage import Coverage, CoveredResidual, CoveredStructured
from collectors.control.features import (
    FEATURES,
    LAG_FEATURES,
    MEASURED_FEATURES,
    CorrectionFileError,
    features,
)
from collectors.control.fit_records import check_fit, check_same_fit, correction_path
from collectors.plants.bicycle import BicycleParams
from lfbl_data.errors import first_line


class LinearStructuredCorrection:
    """Δβ = W_β φ(x), Δα = W_α φ(x) (implements StructuredCorrection)."""

    def __init__(self, names: tuple[str, ...], offset: np.ndarray, gain: np.ndarray) -> None:
        self.names = tuple(names)
        self.offset = np.asarray(offset, dtype=float)  # (2, F)
        self.gain = np.asarray(gain, dtype=float)  # (2, 2, F)

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        phi = features(self.names, x)
        return phi @ self.offset.T, np.einsum("...f,ijf->...ij", phi, self.gain)

    def to_json(self) -> dict:
        return {
            "kind": "structured-linear",
            "features": list(self.names),
            "offset": self.offset.tolist(),
            "gain": self.gain.tolist(),
        }


class PolicyCorrection:
    """A policy π on named features, its action scaled by ``action_scale``: π maps a float32 array
    of features (rows, F) to actions (rows, A) — a torch.export program or an ONNX model from a file,
    or a learner's own ``predict`` while it trains."""

    def __init__(
        self, names: tuple[str, ...], policy: Callable[[np.ndarray], np.ndarray], action_scale: np.ndarray
    ) -> None:
        self.names = tuple(names)
        self.policy = policy
        self.action_scale = np.asarray(action_scale, dtype=float)

    def act(self, phi: np.ndarray) -> np.ndarray:
        action = np.asarray(self.policy(phi.reshape(-1, phi.shape[-1]).astype(np.float32)), dtype=float)
        return (action * self.action_scale).reshape(*phi.shape[:-1], -1)


class PolicyResidual(PolicyCorrection):
    """Δu = action_scale ⊙ π(φ(x, v)) (implements ResidualCorrection)."""

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.act(features(self.names, x, v))


class PolicyStructured(PolicyCorrection):
    """(Δβ, Δα) = action_scale ⊙ π(φ(x)), six numbers (implements StructuredCorrection)."""

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = self.act(features(self.names, x))
        return a[..., :2], a[..., 2:].reshape(*a.shape[:-1], 2, 2)


def load_policy(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """A policy file as a numpy function: ``.onnx`` runs on onnxruntime, ``.pt2`` is a torch.export
    program, anything else TorchScript (what lfbl wrote before torch deprecated it).

    Raises:
        CorrectionFileError: the file is missing or is not such a model.
    """
    if not path.is_file():
        raise CorrectionFileError(f"the correction's policy file '{path}' does not exist")
    loaders = {".onnx": load_onnx, ".pt2": load_program}
    return loaders.get(path.suffix, load_torchscript)(path)


def load_onnx(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """An ONNX model (one float32 input) as a numpy function, on onnxruntime's CPU provider."""
    import onnxruntime

    try:
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as err:  # onnxruntime raises its own error kinds for a bad file
        raise CorrectionFileError(f"'{path}' is not an ONNX model ({first_line(err)})") from None
    name = session.get_inputs()[0].name

    def policy(phi: np.ndarray) -> np.ndarray:
        return session.run(None, {name: np.ascontiguousarray(phi, dtype=np.float32)})[0]

    return policy


def load_program(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """A ``torch.export`` program from ``path`` as a numpy function (only these files need torch).

    Raises:
        CorrectionFileError: the file is not a saved program.
    """
    import torch

    try:
        module = torch.export.load(str(path)).module()
    except Exception as err:  # torch raises many kinds (zip, pickle, version) for a file that is not one
        raise CorrectionFileError(f"'{path}' is not a torch.export program ({first_line(err)})") from None

    def policy(phi: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return module(torch.as_tensor(phi)).numpy()

    return policy


def load_torchscript(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """A TorchScript module from ``path`` (lfbl's files before torch.export) as a numpy function.

    Raises:
        CorrectionFileError: the file is not a TorchScript module.
    """
    import torch

    try:
        with warnings.catch_warnings():  # torch.jit.load's deprecation note
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as err:
        raise CorrectionFileError(f"'{path}' is not a TorchScript policy ({first_line(err)})") from None

    def policy(phi: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return module(torch.as_tensor(phi)).numpy()

    return policy


POLICY_KINDS = {
    "residual-policy": PolicyResidual,
    "structured-policy": PolicyStructured,
    "residual-torchscript": PolicyResidual,  # the names before ONNX, still read
    "structured-torchscript": PolicyStructured,
}
ACTIONS = {kind: 2 if kind.startswith("residual") else 6 for kind in POLICY_KINDS}
"""How many numbers each policy kind's action has: Δu (2), or (Δβ, Δα) (2 + 4)."""


def _array(spec: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """``spec[key]`` as a finite float array of ``shape``, or a CorrectionFileError naming it."""
    try:
        value = np.asarray(spec[key], dtype=float)
    except KeyError:
        raise CorrectionFileError(f"'{path}' has no '{key}'") from None
    except (TypeError, ValueError):
        raise CorrectionFileError(f"'{path}': '{key}' is not an array of numbers") from None
    if value.shape != shape:
        raise CorrectionFileError(
            f"'{path}': '{key}' has shape {value.shape}, but its features make it {shape}: the file was"
            " edited or damaged; refit the correction with lfbl-learn (or restore the file)"
        )
    if not np.isfinite(value).all():
        raise CorrectionFileError(f"'{path}': '{key}' holds NaN or inf; refit the correction with lfbl-learn")
    if np.abs(value).max(initial=0.0) > MAX_WEIGHT:
        raise CorrectionFileError(
            f"'{path}': '{key}' holds {np.abs(value).max():.3g}, over {MAX_WEIGHT:g}: such a correction "
            "saturates every input; refit it (a ridge weight tames an ill-posed fit)"
        )
    return value


MAX_WEIGHT = 1e6
"""Largest magnitude a correction file may hold (fitted weights are O(1)–O(100) in SI or Box2D units)."""


def _feature_names(spec: dict, path: Path) -> tuple[str, ...]:
    names = spec.get("features")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise CorrectionFileError(f"'{path}': 'features' must be a non-empty list of feature names")
    if unknown := [n for n in names if n not in FEATURES]:
        raise CorrectionFileError(f"'{path}': unknown feature(s) {unknown}; known: {sorted(FEATURES)}")
    return tuple(names)


class EnsembleStructured:
    """The mean (Δβ, Δα) of several structured corrections (implements StructuredCorrection)."""

    def __init__(self, members: list) -> None:
        self.members = members

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        parts = [m(x) for m in self.members]
        return np.mean([p[0] for p in parts], axis=0), np.mean([p[1] for p in parts], axis=0)


class EnsembleResidual:
    """The mean Δu(x, v) of several residual corrections (implements ResidualCorrection)."""

    def __init__(self, members: list) -> None:
        self.members = members

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.mean([m(x, v) for m in self.members], axis=0)


class WeightedStructured:
    """w·(Δβ, Δα) of a structured correction: the law u = (1 − w)·u_nominal + w·u_learned, as
    β_m + wΔβ + (α_m + wΔα)·v is (implements StructuredCorrection)."""

    def __init__(self, correction, weight: float) -> None:
        self.correction, self.weight = correction, weight

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        delta_beta, delta_alpha = self.correction(x)
        return self.weight * delta_beta, self.weight * delta_alpha


class WeightedResidual:
    """w·Δu(x, v) of a residual correction: again u = (1 − w)·u_nominal + w·u_learned."""

    def __init__(self, correction, weight: float) -> None:
        self.correction, self.weight = correction, weight

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.weight * self.correction(x, v)


STRUCTURED = (
    LinearStructuredCorrection,
    PolicyStructured,
    EnsembleStructured,
    WeightedStructured,
    CoveredStructured,
)
"""The correction types that act on the controller's (Δβ, Δα) hook; the others add Δu."""


def _ensemble(spec: dict, path: Path, covered: bool) -> EnsembleStructured | EnsembleResidual:
    """An ``ensemble`` correction file: the mean of its members (paths relative to the file)."""
    members = spec.get("members")
    if not isinstance(members, list) or len(members) < 2 or not all(isinstance(m, str) for m in members):
        raise CorrectionFileError(f"'{path}': 'members' must list at least two correction files")
    return ensemble_of([path.parent / m for m in members], where=f"'{path}': ", covered=covered)


def ensemble_of(
    paths: list[Path], where: str = "", covered: bool = False
) -> EnsembleStructured | EnsembleResidual:
    """The mean of the corrections at ``paths`` (files or their folders), all of one kind, each held to
    its own coverage (with ``covered``).

    Raises:
        CorrectionFileError: a member is an ensemble itself, or the members mix kinds.
    """
    check_same_fit(paths)
    loaded = []
    for member in paths:
        correction = load_correction(member, covered)
        if isinstance(correction, EnsembleStructured | EnsembleResidual):
            raise CorrectionFileError(f"{where}member '{member}' is itself an ensemble; list its members")
        loaded.append(correction)
    structured = [isinstance(m, STRUCTURED) for m in loaded]
    if any(structured) != all(structured):
        raise CorrectionFileError(
            f"{where}the members mix structured corrections (Δβ, Δα) and residual ones (Δu): an ensemble "
            "averages one kind"
        )
    return EnsembleStructured(loaded) if structured[0] else EnsembleResidual(loaded)


def policy_probe(width: int) -> np.ndarray:
    """Feature rows a policy is checked on when loaded: zeros, and seeded draws from unit to a
    hundred times the unit spread (features are physical values: speeds, angles, their products), so
    a policy that gives NaN or inf for a part of its input range is refused on load."""
    rng = np.random.default_rng(0)
    scale = np.repeat([1.0, 10.0, 100.0], 8)[:, None]
    return np.concatenate([np.zeros((1, width)), scale * rng.standard_normal((24, width))]).astype(np.float32)


def _checked_policy(spec: dict, kind: str, names: tuple[str, ...], path: Path) -> PolicyCorrection:
    if not isinstance(spec.get("policy"), str):
        raise CorrectionFileError(
            f"'{path}': 'policy' must name the policy file beside it (policy.pt2 or policy.onnx)"
        )
    actions = ACTIONS[kind]
    scale = _array(spec, "action_scale", (actions,), path)
    policy = load_policy(path.parent / spec["policy"])
    try:  # a module of another model fails here, not in the middle of a rollout
        probe = np.asarray(policy(policy_probe(len(names))), dtype=float)
    except Exception as err:  # torch and onnxruntime raise their own error types for wrong inputs
        raise CorrectionFileError(
            f"'{path.parent / spec['policy']}' does not take {len(names)} features ({type(err).__name__}): "
            "it is not this correction's policy"
        ) from None
    if probe.shape != (len(policy_probe(len(names))), actions) or not np.isfinite(probe).all():
        raise CorrectionFileError(
            f"'{path.parent / spec['policy']}' maps {len(names)} features to shape {probe.shape[1:]} "
            f"(finite: {bool(np.isfinite(probe).all())}), but a {kind} needs {actions} finite numbers"
        )
    return POLICY_KINDS[kind](names, policy, scale)


def load_correction(path: str | Path, covered: bool = False) -> StructuredCorrection | ResidualCorrection:
    """Load a ``correction.json`` (or the folder holding it) written by ``lfbl-learn``, checking its
    kind, feature names, array shapes, finite values and (for a policy) what the policy computes;
    with ``covered``, a correction that records its ``coverage`` is held to it (:class:`Coverage`).

    Raises:
        FileNotFoundError: no file at ``path``.
        CorrectionFileError: the file is not a valid correction.
    """
    path = correction_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no learned correction at '{path}': pass a correction.json from lfbl-learn")
    try:
        spec = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CorrectionFileError(f"'{path}' is not a JSON correction file ({err})") from None
    kind = spec.get("kind") if isinstance(spec, dict) else None
    if kind == "ensemble":
        return _ensemble(spec, path, covered)
    if kind == "structured-linear":
        names = _feature_names(spec, path)
        offset = _array(spec, "offset", (2, len(names)), path)
        correction = LinearStructuredCorrection(names, offset, _array(spec, "gain", (2, 2, len(names)), path))
    elif kind in POLICY_KINDS:
        correction = _checked_policy(spec, kind, _feature_names(spec, path), path)
    else:
        correction = None
    if correction is not None:
        if not covered or "coverage" not in spec:
            return correction
        coverage = Coverage.from_json(spec["coverage"], path)
        covered_kind = CoveredStructured if isinstance(correction, STRUCTURED) else CoveredResidual
        return covered_kind(correction, coverage)
    known = ["structured-linear", *POLICY_KINDS, "ensemble"]
    raise CorrectionFileError(f"'{path}' has correction kind {kind!r}; lfbl-learn writes one of {known}")


def with_correction(
    model: BicycleParams,
    config: ControllerConfig,
    correction: StructuredCorrection | ResidualCorrection | None,
) -> LinearizingController:
    """The linearizing controller of ``model`` with ``correction`` on the hook its kind uses."""
    if correction is None:
        return LinearizingController(model, config)
    if isinstance(correction, STRUCTURED):
        return LinearizingController(model, config, correction=correction)
    return LinearizingController(model, config, residual=correction)


def learned_controller(
    model: BicycleParams,
    config: ControllerConfig,
    path: str | Path | None,
    *,
    plant: str,
    lag_state: bool = False,
    measured: bool = False,
    weight: float = 1.0,
    covered: bool = False,
) -> LinearizingController:
    """The linearizing controller of ``model`` with the correction at ``path`` (none if None), on a
    ``plant`` kind, which gives CarRacing's lag state (``lag_state``) or not, and a recorded car's
    measured signals (``measured``: scoring on an imported log) or not; ``weight`` w < 1 drives the
    blend u = (1 − w)·u_nominal + w·u_learned; ``covered`` holds the correction to the states it was
    fitted on (its ``coverage``, :class:`Coverage`), False lets it extrapolate.

    Raises:
        CorrectionFileError: the file is not a correction, it was fitted for another plant or model
            (:func:`check_fit`), or it takes features the plant lacks.
    """
    correction = None if path is None else load_correction(path, covered)
    names = getattr(correction, "names", ())
    if (needs := [n for n in names if n in MEASURED_FEATURES]) and not measured:
        raise CorrectionFileError(
            f"the correction '{path}' takes signals only a recorded car's log has ({', '.join(needs)}): "
            "score it offline with lfbl-report on that log; to drive a plant here, learn it without them"
        )
    needs = [n for n in names if n in LAG_FEATURES]
    if needs and not lag_state:
        raise CorrectionFileError(
            f"the correction '{path}' takes CarRacing's lag features ({', '.join(needs)}), which only the "
            "CarRacing stack gives: drive it with lfbl-collect carracing --policy stack"
        )
    if path is not None:
        check_fit(path, plant, model)
    if correction is not None and weight != 1.0:
        kind = WeightedStructured if isinstance(correction, STRUCTURED) else WeightedResidual
        correction = kind(correction, weight)
    return with_correction(model, config, correction)
