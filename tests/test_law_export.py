"""The whole law as one ONNX graph: u(x, v) on onnxruntime equals the Python controller (nominal,
least squares, direct, SAC) to 1e-6, on the log's steps and on states it never saw, one row at a
time too; what it cannot export yet is refused in one line."""

from __future__ import annotations

import json
import os

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from collectors.control.corrections import CorrectionFileError, learned_controller
from collectors.control.features import correction_state
from collectors.plants.bicycle import BicycleParams
from learners.direct_model import DirectConfig
from learners.evaluate import controller_of, model_of
from learners.law_export import TOLERANCE, term_scale, write_law
from learners.lstsq import LstsqConfig
from learners.run_learner import run_direct, run_lstsq
from lfbl_data import read_log
from tests.helpers import FIXTURES
from tests.test_bad_inputs import invoke

pytestmark = pytest.mark.xdist_group("law-export")  # one worker builds its learned laws once

LOG = FIXTURES / "bicycle_small.mcap"


@pytest.fixture(scope="module")
def learned(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("law")
    run_lstsq(LstsqConfig(), LOG, d / "lstsq", quiet=True)
    run_direct(DirectConfig(max_epochs=5, model="mlp", hidden_units=(16, 16)), LOG, d / "direct", quiet=True)
    quick = ["--steps", "30", "--quiet", "--set", "batch_size=16", "--set", "eval_every=10"]
    code, _, err = invoke("lfbl-learn", ["sac", "--log", str(LOG), "--out", str(d / "sac"), *quick])
    assert code == 0, err
    return {"dir": d, "lstsq": d / "lstsq", "direct": d / "direct", "sac": d / "sac"}


@pytest.fixture(scope="module")
def exported(learned) -> dict:
    """Each law written once (None: the nominal), with what ``write_law`` said of it."""
    laws = {}
    for name in (None, "lstsq", "direct", "sac"):
        laws[name] = write_law(None if name is None else learned[name], LOG, learned["dir"] / f"{name}.onnx")
    return laws


def _unseen_states(n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(4)
    x = rng.uniform([-20, -20, -np.pi, -0.2, -0.6], [20, 20, np.pi, 4.0, 0.6], size=(n, 5))
    x[:20, 3] = rng.uniform(-0.09, 0.09, 20)  # inside the V → 0 guard
    return x, rng.normal(0, 2, size=(n, 2))


@pytest.mark.parametrize("name", [None, "lstsq", "direct", "sac"])
def test_the_onnx_law_is_the_python_controller(learned, exported, name):
    correction, result = None if name is None else learned[name], exported[name]
    assert result["largest_difference"] <= TOLERANCE
    log = read_log(LOG)
    controller = learned_controller(model_of(log), controller_of(log), correction, plant="bicycle")
    session = onnxruntime.InferenceSession(result["path"], providers=["CPUExecutionProvider"])
    x, v = _unseen_states(300)
    u = session.run(None, {"x": x, "v": v})[0]
    expected, scale = controller(x, v).u_cmd, term_scale(controller, x, v)
    assert np.abs(expected).max() > 0.1 and (np.abs(u - expected) / scale).max() <= TOLERANCE
    one = session.run(None, {"x": x[:1], "v": v[:1]})[0]  # one row at a time, as a car calls it
    assert (np.abs(one - expected[:1]) / scale[:1]).max() <= TOLERANCE
    columns = json.loads({p.key: p.value for p in onnx.load(result["path"]).metadata_props}["lfbl.columns"])
    assert (
        columns[:5] == ["p_x", "p_y", "psi", "V", "beta"]
        and len(columns) == correction_state(log.steps).shape[1]
    )


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit, to write an older lfbl's policy
def test_what_the_law_export_does_not_take_is_refused_in_one_line(learned, tmp_path):
    direct = learned["direct"] / "correction.json"
    spec = json.loads(direct.read_text())
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "correction.json").write_text(json.dumps(spec | {"policy": "policy.pt"}))
    torch.jit.script(torch.nn.Linear(len(spec["features"]), 6)).save(str(tmp_path / "old" / "policy.pt"))
    with pytest.raises(CorrectionFileError, match=r"not a torch\.export program"):
        write_law(tmp_path / "old", LOG, tmp_path / "a.onnx")
    (tmp_path / "ens").mkdir()
    members = [os.path.relpath(learned[n] / "correction.json", tmp_path / "ens") for n in ("lstsq", "direct")]
    (tmp_path / "ens" / "correction.json").write_text(json.dumps({"kind": "ensemble", "members": members}))
    code, _, err = invoke("lfbl-learn", ["law", "--controller", str(tmp_path / "ens"), "--log", str(LOG),
                                         "--out", str(tmp_path / "b.onnx")])  # fmt: skip
    assert code == 2 and "export each member" in err and len(err.strip().splitlines()) == 1, err
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "correction.json").write_text("{not json")
    code, _, err = invoke("lfbl-learn", ["law", "--controller", str(tmp_path / "garbage"), "--log", str(LOG),
                                         "--out", str(tmp_path / "c.onnx")])  # fmt: skip
    assert code == 2 and "not a JSON correction file" in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.glob("*.onnx*"))


PARAMS = BicycleParams(l_r=1.3, drag=0.2, accel_gain=2.0, slip_rate_gain=0.7)


def _random_correction(model: str, gains: str, rng: np.random.Generator, size: float):
    """A ForwardCorrection (float64) of PARAMS with every weight drawn at random, ``size`` its scale."""
    from learners.direct_model import ForwardCorrection

    config = DirectConfig(model=model, gains=gains, hidden_units=(8, 8))
    module = ForwardCorrection(config, PARAMS, 0.1, rng.random(4), rng.random(4) + 0.5, [0.3, 2.0]).double()
    torch.manual_seed(int(rng.integers(1000)))
    with torch.no_grad():
        for weight in module.parameters():
            weight.copy_(torch.randn_like(weight) * size)
    return module


@pytest.mark.parametrize("model", ["linear+mlp", "mlp", "linear"])
@pytest.mark.parametrize("gains", ["learned", "nominal"])
def test_the_exported_direct_correction_is_the_trained_module(model, gains):
    """The whole-matrix program direct writes computes ForwardCorrection.forward (1e-12), at any
    speed (inside the V → 0 guard and backwards too) and with every weight nonzero."""
    from learners.direct_export import ExportedCorrection

    rng = np.random.default_rng(5)
    module = _random_correction(model, gains, rng, 1.0)
    speed = np.concatenate([rng.uniform(-0.1, 0.1, 50), [0.0, -0.0], rng.uniform(-5, 40, 500)])
    beta, theta = rng.uniform(-0.6, 0.6, speed.size), rng.uniform(-np.pi, np.pi, speed.size)
    frame = [speed, np.sin(beta), np.cos(beta), np.cos(theta), np.sin(theta)]
    phi = torch.as_tensor(np.column_stack([*frame, rng.normal(size=(speed.size, 4))]))
    with torch.no_grad():
        expected, ours = module(phi), ExportedCorrection(module).in_float64(phi)
    assert expected.abs().max() > 1.0
    np.testing.assert_allclose(
        ours.numpy(), expected.numpy(), rtol=1e-12, atol=1e-12 * float(expected.abs().max())
    )


def test_the_law_graph_stays_small(exported):
    """At batch 1 a graph's latency is its node count (about 0.85 µs a node): the nominal law is a
    handful of whole-matrix ops, and direct's law its layers and a closed-form inverse sharing the
    law's basis (its first graph had 169 nodes, 77 of them Gather/Unsqueeze/Concat; the generic
    law of its program 73; now 40 on the tyre car)."""
    sizes = {}
    for name in (None, "lstsq", "direct"):
        sizes[name] = [node.op_type for node in onnx.load(exported[name]["path"]).graph.node]
        assert exported[name]["graph"] == ("direct" if name == "direct" else "generic")
    assert len(sizes[None]) <= 17 and len(sizes["lstsq"]) <= 17, sizes
    assert len(sizes["direct"]) <= 41 and sizes["direct"].count("Unsqueeze") == 0, sizes["direct"]


@pytest.mark.parametrize("model", ["linear+mlp", "mlp", "linear"])
@pytest.mark.parametrize("gains", ["learned", "nominal"])
def test_directs_few_node_law_is_the_generic_law_of_its_program(model, gains):
    """DirectLaw, read from a direct program's weights, computes what the generic law computes with
    that program (nominal law plus (Δβ, Δα)) in float64, to 1e-12, at any speed (inside the V → 0
    guard and backwards too) and with every weight nonzero; a program it cannot read gives None."""
    from learners.direct_export import ExportedCorrection
    from learners.direct_law import direct_law
    from learners.direct_model import FRAME
    from learners.law_export import Law

    rng = np.random.default_rng(6)
    program = ExportedCorrection(_random_correction(model, gains, rng, 0.3)).eval()
    names = (*FRAME, "V", "sin_beta", "V_sin_beta", "V2_sin_beta")
    spec = {"kind": "structured-policy", "features": names, "module": program, "action_scale": [1.0] * 6}
    speed = np.concatenate([rng.uniform(-0.1, 0.1, 50), [0.0, -0.0], rng.uniform(-5, 40, 500)])
    x = np.column_stack([rng.normal(0, 10, (speed.size, 3)), speed, rng.uniform(-0.6, 0.6, speed.size)])
    x, v = torch.as_tensor(x), torch.as_tensor(rng.normal(0, 3, (speed.size, 2)))
    fused, generic = direct_law(0.1, spec, 5), Law(PARAMS, 0.1, spec, 5)
    fused.float32_features = False  # the exact function (the file rounds the network's inputs)
    with torch.no_grad():
        products = generic.basis(x, v)
        action = program.in_float64(products @ generic.features)
        delta = (action * (v @ generic.spread + generic.ones)) @ generic.sums
        expected, ours = products @ generic.u_weights + delta, fused(x, v)
    assert delta.abs().max() > 0.5
    np.testing.assert_allclose(
        ours.numpy(), expected.numpy(), rtol=1e-12, atol=1e-12 * float(expected.abs().max())
    )
    assert direct_law(0.1, spec | {"action_scale": [2.0] * 6}, 5) is None
    assert direct_law(0.1, spec | {"kind": "residual-policy"}, 5) is None
