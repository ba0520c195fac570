"""Learned models as files: the TorchScript and the ONNX export of a model compute the same actions,
through the loaders the collectors use."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from collectors.control.corrections import load_correction
from collectors.racing.pedals import load_pedal_map
from learners.export import SACActor, export_onnx
from learners.preprocess import PedalNet
from tests.helpers import FIXTURES
from tests.test_bad_inputs import invoke


def test_a_sac_policy_acts_the_same_from_torchscript_and_onnx(tmp_path):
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
    assert (out / "policy.pt").is_file() and (out / "policy.onnx").is_file()
    torchscript = load_correction(out / "correction.json")
    onnx = load_correction(out / "correction-onnx.json")
    rng = np.random.default_rng(0)
    x = rng.uniform([-5, -5, -np.pi, 0.2, -0.5], [5, 5, np.pi, 3.0, 0.5], size=(200, 5))
    v = rng.normal(size=(200, 2))
    actions = torchscript(x, v)
    assert np.abs(actions).max() > 1e-3  # not a policy that outputs nothing
    assert_allclose(onnx(x, v), actions, atol=1e-5)


def test_a_pedal_net_maps_the_same_from_torchscript_and_onnx(tmp_path):
    torch.manual_seed(0)
    net = PedalNet(16, torch.tensor([5.0, 30.0]), torch.tensor([20.0, 15.0]))
    torch.jit.script(net).save(str(tmp_path / "model.pt"))
    export_onnx(net, 2, tmp_path / "model.onnx")
    inputs = np.random.default_rng(1).uniform([-60, 0], [60, 100], size=(300, 2)).astype(np.float32)
    from_script = load_pedal_map(tmp_path / "model.pt")(inputs)
    assert_allclose(load_pedal_map(tmp_path / "model.onnx")(inputs), from_script, atol=1e-5)
    assert from_script.shape == (300, 2) and (from_script >= 0).all() and (from_script <= 1).all()


def test_the_exported_actor_is_d3rlpys_greedy_policy():
    from learners.sac import SACConfig, make_algo

    rng = np.random.default_rng(2)
    mean, std = rng.normal(size=7), rng.uniform(0.5, 2.0, size=7)
    algo = make_algo(SACConfig(seed=0), mean, std)
    algo.create_impl((7,), 2)
    features = (rng.normal(size=(50, 7)) * std + mean).astype(np.float32)
    with torch.no_grad():
        ours = SACActor(algo)(torch.as_tensor(features)).numpy()
    assert_allclose(ours, algo.predict(features), atol=1e-6)


def test_cuda_is_refused_in_one_line_where_torch_sees_none(monkeypatch):
    from learners.sac import torch_device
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

    torch.jit.script(_NaNAbove()).save(str(tmp_path / "model.pt"))
    assert np.isfinite(torch.jit.load(str(tmp_path / "model.pt"))(torch.zeros(1, 2)).numpy()).all()
    with pytest.raises(PedalMapError, match=r"gives NaN or inf pedals \(first at acceleration .*, speed 110"):
        load_pedal_map(tmp_path / "model.pt")
