"""Learned models as files: the torch.export program and the ONNX export of a model compute the same
actions, through the loaders the collectors use (and an older lfbl's TorchScript file still loads)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from collectors.control.corrections import load_correction, load_program
from collectors.racing.pedals import load_pedal_map
from learners.export import SACActor, export_onnx, export_program
from learners.preprocess import PedalNet
from tests.helpers import FIXTURES
from tests.test_bad_inputs import invoke


def test_a_sac_policy_acts_the_same_from_its_torch_export_program_and_onnx(tmp_path):
    out = tmp_path / "sac"
    argv = [
        "sac",
        "--log",
        str(FIXTURES / "bicycle_small.mcap"),
        "--out",
        str(out),
        "--steps",
        "30",
        "--quiet",
    ]
    settings = ["--set", "batch_size=16", "--set", "eval_every=10", "--set", 'select="best-step"']
    code, _, err = invoke("lfbl-learn", [*argv, *settings])
    assert code == 0, err
    assert (out / "policy.pt2").is_file() and (out / "policy.onnx").is_file()
    assert json.loads((out / "correction.json").read_text())["policy"] == "policy.pt2"
    program = load_correction(out / "correction.json")
    onnx = load_correction(out / "correction-onnx.json")
    rng = np.random.default_rng(0)
    x = rng.uniform([-5, -5, -np.pi, 0.2, -0.5], [5, 5, np.pi, 3.0, 0.5], size=(200, 5))
    v = rng.normal(size=(200, 2))
    actions = program(x, v)
    assert np.abs(actions).max() > 1e-3  # not a policy that outputs nothing
    assert_allclose(onnx(x, v), actions, atol=1e-5)


def test_a_pedal_net_maps_the_same_from_its_program_and_onnx_and_as_trained(tmp_path):
    torch.manual_seed(0)
    net = PedalNet(16, torch.tensor([5.0, 30.0]), torch.tensor([20.0, 15.0]))
    export_program(net, 2, tmp_path / "model.pt2")
    export_onnx(net, 2, tmp_path / "model.onnx")
    inputs = np.random.default_rng(1).uniform([-60, 0], [60, 100], size=(300, 2)).astype(np.float32)
    from_program = load_pedal_map(tmp_path)(inputs)  # the folder means model.pt2
    with torch.no_grad():
        assert np.array_equal(from_program, net(torch.as_tensor(inputs)).numpy())  # bit for bit
    assert_allclose(load_pedal_map(tmp_path)(inputs[:1]), from_program[:1], atol=1e-6)  # one row, too
    assert_allclose(load_pedal_map(tmp_path / "model.onnx")(inputs), from_program, atol=1e-5)
    assert from_program.shape == (300, 2) and (from_program >= 0).all() and (from_program <= 1).all()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit, to write the old file
def test_an_older_lfbls_torchscript_pedal_net_still_loads(tmp_path):
    torch.manual_seed(0)
    net = PedalNet(16, torch.tensor([5.0, 30.0]), torch.tensor([20.0, 15.0]))
    torch.jit.script(net).save(str(tmp_path / "model.pt"))
    inputs = np.random.default_rng(1).uniform([-60, 0], [60, 100], size=(50, 2)).astype(np.float32)
    with torch.no_grad():
        assert_allclose(load_pedal_map(tmp_path)(inputs), net(torch.as_tensor(inputs)).numpy(), atol=1e-7)


def test_the_exported_actor_is_d3rlpys_greedy_policy():
    from learners.sac_config import SACConfig, make_algo

    rng = np.random.default_rng(2)
    mean, std = rng.normal(size=7), rng.uniform(0.5, 2.0, size=7)
    algo = make_algo(SACConfig(seed=0), mean, std)
    algo.create_impl((7,), 2)
    features = (rng.normal(size=(50, 7)) * std + mean).astype(np.float32)
    with torch.no_grad():
        ours = SACActor(algo)(torch.as_tensor(features)).numpy()
    assert_allclose(ours, algo.predict(features), atol=1e-6)


def test_cuda_is_refused_in_one_line_where_torch_sees_none(monkeypatch):
    from learners.sac_config import torch_device
    from lfbl_data.config import ConfigError

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="sees no CUDA device here: use --device cpu"):
        torch_device("cuda")
    assert torch_device("cpu") == "cpu"


class _NaNAbove(torch.nn.Module):
    """A pedal net that is finite at rest and NaN for fast cars: a zero probe would pass it."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pedals = torch.sigmoid(x)
        return torch.where(x[:, 1:2] > 100.0, torch.full_like(pedals, float("nan")), pedals)


def test_a_pedal_net_that_gives_nan_anywhere_in_its_range_is_refused_on_load(tmp_path):
    from collectors.racing.pedals import PedalMapError

    export_program(_NaNAbove(), 2, tmp_path / "model.pt2")
    assert np.isfinite(load_program(tmp_path / "model.pt2")(np.zeros((1, 2), np.float32))).all()
    with pytest.raises(PedalMapError, match=r"gives NaN or inf pedals \(first at acceleration .*, speed 110"):
        load_pedal_map(tmp_path / "model.pt2")
