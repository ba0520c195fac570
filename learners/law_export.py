"""The whole linearizing law as one ONNX graph a car can run: u from (x, v), the correction inside.

``lfbl-learn law`` writes ``law.onnx``: u = [β_m(x) + Δβ(x)] + [α_m(x) + Δα(x)] v + Δu(x, v) with the
nominal model's closed forms, the V → 0 guard, the correction's features and its coefficients or
policy, in float64 (the policy itself in float32, as the Python controller runs it). Inputs: ``x``,
rows of the correction state (the model state (p_x, p_y, ψ, V, β), then CarRacing's lag slots, then a
recorded car's measured signals: ``lfbl.columns`` in the graph's metadata names every column), and
``v``, rows of virtual inputs; output ``u``. The nominal law (no correction) is exported the same way.
It is checked against the Python controller before it is written (equal to 1e-6 relative to the
size of the terms it sums, :data:`TOLERANCE`, else refused).

Supported: ``structured-linear`` (least squares), ``structured-policy`` (direct, SAC structured) and
``residual-policy`` (SAC) corrections whose policy is a ``torch.export`` program (``policy.pt2``); a
direct program's law is computed from its weights in about half the nodes
(:mod:`learners.direct_law`), where it passes the same check (else the generic law is written). Not
yet: ensembles, a correction held to its coverage or weighted, CarRacing's lag features.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from collectors.control.controller import LinearizingController
from collectors.control.corrections import CorrectionFileError, correction_path, load_correction
from collectors.control.features import LAG_FEATURES, MEASURED
from collectors.plants.bicycle import BicycleParams
from learners.export import export_onnx_inputs
from learners.law_basis import FEATURE_TERMS, LawBasis
from learners.matrix_ops import matrix

TOLERANCE = 1e-6
"""the largest difference allowed between the graph's u and the Python controller's, relative to the
size of the terms the law sums (:func:`term_scale`): the Python controller rounds a policy's
features and outputs to float32 (about 6e-8 of each), and a gain's product with a v of 10 m/s² makes
that 1e-6 of a u that the sum's cancellation leaves near 0.6 (measured on direct corrections of the
tyre car, whose exported law is computed in float64 throughout: :mod:`learners.direct_law`)"""


def term_scale(controller: LinearizingController, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per row and input, the size of the terms the law sums, max(1, |u(x, 0)| + Σ_j |u(x, v_j e_j) −
    u(x, 0)|): the drift and each virtual input's share, each after its own corrections, before
    they cancel in the sum."""
    offset = controller(x, np.zeros_like(v)).u_cmd
    scale = np.abs(offset)
    for j in range(v.shape[1]):
        one = np.zeros_like(v)
        one[:, j] = v[:, j]
        scale = scale + np.abs(controller(x, one).u_cmd - offset)
    return np.maximum(1.0, scale)


def _nominal_terms(p: BicycleParams) -> list[tuple[int, float, tuple[str, ...]]]:
    """u = β_m(x) + α_m(x) v of the model as (output, coefficient, product of basis columns)."""
    ka, kb = p.accel_gain, p.slip_rate_gain
    return [
        (0, p.drag / ka, ("V",)),
        (0, 1 / ka, ("cos_theta", "v_1")),
        (0, 1 / ka, ("sin_theta", "v_2")),
        (1, -1 / (p.l_r * kb), ("V", "sin_beta")),
        (1, -1 / kb, ("sin_theta", "inv_V", "v_1")),
        (1, 1 / kb, ("cos_theta", "inv_V", "v_2")),
    ]


class Law(nn.Module):
    """u(x, v) of a model, a speed floor and an optional correction (see the module's docstring), for
    rows of ``columns`` state columns: the nominal law and a linear correction are one sum of products
    of the basis (:class:`LawBasis`), a policy's features a selection of those products; a direct
    program's law is :class:`learners.direct_law.DirectLaw`'s."""

    def __init__(
        self, model: BicycleParams, speed_floor: float, correction: dict | None, columns: int
    ) -> None:
        super().__init__()
        self.kind = None if correction is None else correction["kind"]
        names = () if correction is None else tuple(correction["features"])
        u_terms = _nominal_terms(model)
        if self.kind == "structured-linear":
            offset, gain = np.asarray(correction["offset"]), np.asarray(correction["gain"])
            for f, name in enumerate(names):
                for i in range(2):
                    u_terms.append((i, offset[i, f], FEATURE_TERMS[name]))
                    u_terms += [(i, gain[i, j, f], (*FEATURE_TERMS[name], f"v_{j + 1}")) for j in range(2)]
        terms = [f for *_, f in u_terms] + [FEATURE_TERMS[n] for n in names]
        self.basis = LawBasis(speed_floor, names, terms, columns)
        self.register_buffer("u_weights", self.basis.weights(u_terms, 2))
        if self.kind in ("structured-policy", "residual-policy"):
            take = [(f, 1.0, FEATURE_TERMS[n]) for f, n in enumerate(names)]
            self.register_buffer("features", self.basis.weights(take, len(names)))
            self.policy = correction["module"]
            self.register_buffer("scale", torch.as_tensor(correction["action_scale"], dtype=torch.float64))
        if self.kind == "structured-policy":  # Δβ + Δα v: six products a_k · (1, 1, v_1, v_2, v_1, v_2)
            self.register_buffer("spread", matrix(2, {(0, 2): 1, (0, 4): 1, (1, 3): 1, (1, 5): 1}, 6))
            self.register_buffer("ones", torch.tensor([1.0, 1, 0, 0, 0, 0], dtype=torch.float64))
            sums = {(0, 0): 1, (2, 0): 1, (3, 0): 1, (1, 1): 1, (4, 1): 1, (5, 1): 1}
            self.register_buffer("sums", matrix(6, sums, 2))

    def train(self, mode: bool = True) -> Law:
        """The law has no training mode (its policy is an exported program, which refuses one)."""
        return self

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        products = self.basis(x, v)
        u = products @ self.u_weights
        if self.kind is None or self.kind == "structured-linear":
            return u
        action = self.policy((products @ self.features).float()).double() * self.scale
        if self.kind == "residual-policy":
            return u + action
        return u + ((action * (v @ self.spread + self.ones)) @ self.sums)


def law_correction(path: str | Path | None) -> dict | None:
    """A correction file's spec, its policy loaded as a torch module, for :class:`Law`.

    Raises:
        CorrectionFileError: a kind or a policy file the exported law does not take yet.
    """
    if path is None:
        return None
    load_correction(path)  # the loader's own checks first: a damaged or foreign file is refused there
    path = correction_path(path)
    spec = json.loads(path.read_text())
    kind = spec.get("kind")
    kinds = {"structured-linear", "structured-policy", "residual-policy"}
    if kind not in kinds:
        raise CorrectionFileError(
            f"'{path}' is a {kind!r} correction; lfbl-learn law exports {', '.join(sorted(kinds))} (an "
            "ensemble: export each member)"
        )
    if lag := [n for n in spec["features"] if n in LAG_FEATURES]:
        raise CorrectionFileError(
            f"'{path}' reads CarRacing's lag features ({', '.join(lag)}): not exported yet"
        )
    if kind != "structured-linear":
        policy = path.parent / spec["policy"]
        if policy.suffix != ".pt2":
            raise CorrectionFileError(
                f"'{policy}' is not a torch.export program (policy.pt2): export the law from the "
                "correction.json this lfbl's learners write (refit, or pass the folder's correction.json)"
            )
        spec = spec | {"module": torch.export.load(str(policy)).module()}
    return spec


def export_law(law: Law, columns: int, path: Path) -> Path:
    """Write ``law`` as ONNX (float64 rows of ``columns`` state columns and 2 virtual inputs)."""
    examples = (torch.zeros(2, columns, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64))
    return export_onnx_inputs(law.eval(), examples, ["x", "v"], path, output="u")


def law_difference(path: Path, controller: LinearizingController, x: np.ndarray, v: np.ndarray) -> float:
    """The largest difference between the ONNX law at ``path`` (onnxruntime) and ``controller``,
    relative to the size of the law's terms (see :data:`TOLERANCE`)."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ours = session.run(None, {"x": np.ascontiguousarray(x, dtype=np.float64), "v": v.astype(np.float64)})[0]
    expected = controller(x, v).u_cmd
    return float(np.nanmax(np.abs(ours - expected) / term_scale(controller, x, v)))


def state_columns(width: int) -> list[str]:
    """The names of a correction state's first ``width`` columns (what ``x`` of the law holds)."""
    from collectors.plants.carracing import LAG_STATE

    names = ["p_x", "p_y", "psi", "V", "beta", *LAG_STATE, *(f"measured.{n}" for n in MEASURED)]
    return names[:width]


def write_law(correction: Path | None, log_path: Path, out: Path, overwrite: bool = False) -> dict:
    """Export the law of ``correction`` (None: the nominal) for the model and controller settings of the
    log at ``log_path``, check it against the Python controller on every logged step, and write it
    to ``out`` (an ONNX file); returns what was checked.

    Raises:
        CorrectionFileError: the correction cannot be exported, or the graph differs from the
            Python controller by more than :data:`TOLERANCE` (nothing is then left at ``out``).
    """
    import onnx

    from collectors.control.corrections import learned_controller
    from collectors.control.features import correction_state, has_lag_state, has_measured
    from learners.direct_law import direct_law
    from learners.evaluate import controller_of, model_of
    from learners.learning_log import read_learning_log
    from lfbl_data.files import check_output

    check_output(out, overwrite)
    log = read_learning_log(log_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    model, config = model_of(log), controller_of(log)
    spec = law_correction(correction)
    controller = learned_controller(
        model, config, correction, plant=log.plant_kind,
        lag_state=has_lag_state(log.steps), measured=has_measured(log.steps),
    )  # fmt: skip
    x = correction_state(log.steps)
    v = log.steps.select("v.a_x", "v.a_y").to_numpy()
    # direct's few-node law first (float64 throughout, so a hair from the controller's float32 policy),
    # the generic law (the controller's own arithmetic) where it misses the tolerance
    fused = None if spec is None else direct_law(config.speed_floor, spec, x.shape[1])
    laws = [law for law in (fused, Law(model, config.speed_floor, spec, x.shape[1])) if law is not None]
    tmp = out.with_name(out.name + ".tmp")
    try:
        for law in laws:
            export_law(law, x.shape[1], tmp)
            difference = law_difference(tmp, controller, x, v)
            if difference <= TOLERANCE:
                break
        else:
            raise CorrectionFileError(
                f"the exported law differs from the Python controller by {difference:.3g} (relative) on the "
                f"log's steps, over {TOLERANCE:g}: not written; report it with the correction"
            )
        graph = onnx.load(str(tmp))
        nodes = len(graph.graph.node)
        graph.metadata_props.add(key="lfbl.columns", value=json.dumps(state_columns(x.shape[1])))
        graph.metadata_props.add(key="lfbl.model", value=json.dumps(vars(model)))
        onnx.save(graph, str(tmp))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return {
        "path": str(out), "steps": len(x), "largest_difference": difference, "columns": x.shape[1],
        "nodes": nodes, "graph": "direct" if law is fused else "generic",
    }  # fmt: skip
