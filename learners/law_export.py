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
``residual-policy`` (SAC) corrections whose policy is a ``torch.export`` program (``policy.pt2``).
Not yet: ensembles, a correction held to its coverage or weighted, CarRacing's lag features.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from collectors.control.controller import LinearizingController
from collectors.control.corrections import CorrectionFileError, correction_path, load_correction
from collectors.control.features import LAG_FEATURES, MEASURED, MEASURED_START
from collectors.plants.bicycle import BicycleParams
from learners.export import export_onnx_inputs

TOLERANCE = 1e-6
"""the largest difference allowed between the graph's u and the Python controller's, relative to the
size of the terms the law sums, max(1, |u(x, 0)| + |u(x, v) − u(x, 0)|) per input: a float32 policy's
output may round one unit in its last place apart on the two runtimes (about 1e-7 of a gain), which
the gain's product with a v of 10 m/s² makes 1e-6 of a u that the sum's cancellation leaves near 0.6
(measured on a direct correction of the tyre car)"""


def _feature(name: str, x: torch.Tensor, v: torch.Tensor, speed_floor: float) -> torch.Tensor:
    """One named feature (collectors.control.features.FEATURES) of torch rows."""
    speed, beta, theta = x[:, 3], x[:, 4], x[:, 2] + x[:, 4]
    if name in MEASURED:
        return x[:, MEASURED_START + MEASURED.index(name)]
    simple = {
        "one": lambda: torch.ones_like(speed),
        "V": lambda: speed,
        "V_sin_beta": lambda: speed * torch.sin(beta),
        "V2_sin_beta": lambda: speed**2 * torch.sin(beta),
        "sin_beta": lambda: torch.sin(beta),
        "cos_beta": lambda: torch.cos(beta),
        "cos_theta": lambda: torch.cos(theta),
        "sin_theta": lambda: torch.sin(theta),
        "cos_theta_over_V": lambda: torch.cos(theta) / _guarded(speed, speed_floor),
        "sin_theta_over_V": lambda: torch.sin(theta) / _guarded(speed, speed_floor),
        "v_1": lambda: v[:, 0],
        "v_2": lambda: v[:, 1],
        "V_yaw_rate": lambda: speed * x[:, MEASURED_START + MEASURED.index("yaw_rate")],
    }
    return simple[name]()


def _guarded(speed: torch.Tensor, floor: float) -> torch.Tensor:
    """V, or ±floor where |V| < floor (collectors.control.controller.guarded_speed)."""
    return torch.where(speed.abs() < floor, torch.where(speed < 0, -floor, floor).to(speed.dtype), speed)


class Law(nn.Module):
    """u(x, v) of a model, a speed floor and an optional correction (see the module's docstring)."""

    def __init__(self, model: BicycleParams, speed_floor: float, correction: dict | None) -> None:
        super().__init__()
        self.model, self.floor = model, speed_floor
        self.kind = None if correction is None else correction["kind"]
        self.names = () if correction is None else tuple(correction["features"])
        if self.kind == "structured-linear":
            self.register_buffer("offset", torch.as_tensor(correction["offset"], dtype=torch.float64))
            self.register_buffer("gain", torch.as_tensor(correction["gain"], dtype=torch.float64))
        elif self.kind is not None:
            self.policy = correction["module"]
            self.register_buffer("scale", torch.as_tensor(correction["action_scale"], dtype=torch.float64))

    def train(self, mode: bool = True) -> Law:
        """The law has no training mode (its policy is an exported program, which refuses one)."""
        return self

    def _phi(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return torch.stack([_feature(n, x, v, self.floor) for n in self.names], dim=-1)

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        p = self.model
        speed, beta, theta = x[:, 3], x[:, 4], x[:, 2] + x[:, 4]
        c, s, safe = torch.cos(theta), torch.sin(theta), _guarded(speed, self.floor)
        ka, kb = p.accel_gain, p.slip_rate_gain
        offset = torch.stack([p.drag * speed / ka, -speed / p.l_r * torch.sin(beta) / kb], dim=-1)
        gain = torch.stack(
            [torch.stack([c / ka, s / ka], dim=-1), torch.stack([-s / (kb * safe), c / (kb * safe)], dim=-1)],
            dim=-2,
        )
        residual = torch.zeros_like(v)
        if self.kind == "structured-linear":
            phi = self._phi(x, v)
            offset = offset + phi @ self.offset.T
            gain = gain + torch.einsum("ijf,nf->nij", self.gain, phi)
        elif self.kind == "structured-policy":
            action = self.policy(self._phi(x, v).float()).double() * self.scale
            offset = offset + action[:, :2]
            gain = gain + action[:, 2:].reshape(-1, 2, 2)
        elif self.kind == "residual-policy":
            residual = self.policy(self._phi(x, v).float()).double() * self.scale
        return offset + (gain @ v.unsqueeze(-1)).squeeze(-1) + residual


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
    offset = controller(x, np.zeros_like(v)).u_cmd
    scale = np.maximum(1.0, np.abs(offset) + np.abs(expected - offset))
    return float(np.nanmax(np.abs(ours - expected) / scale))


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
    tmp = out.with_name(out.name + ".tmp")
    try:
        export_law(Law(model, config.speed_floor, spec), x.shape[1], tmp)
        difference = law_difference(tmp, controller, x, v)
        if not difference <= TOLERANCE:
            raise CorrectionFileError(
                f"the exported law differs from the Python controller by {difference:.3g} (relative) on the "
                f"log's steps, over {TOLERANCE:g}: not written; report it with the correction"
            )
        graph = onnx.load(str(tmp))
        graph.metadata_props.add(key="lfbl.columns", value=json.dumps(state_columns(x.shape[1])))
        graph.metadata_props.add(key="lfbl.model", value=json.dumps(vars(model)))
        onnx.save(graph, str(tmp))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"path": str(out), "steps": len(x), "largest_difference": difference, "columns": x.shape[1]}
