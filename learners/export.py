"""Learned models as files the collectors load without learner code: TorchScript and ONNX.

TorchScript (``torch.jit``) is what the project wrote first; torch marks it deprecated, so every
model is also written as ONNX (torch's ``torch.export``-based exporter, run by ``onnxruntime`` in
the collectors). Both files compute the same function (tested).
"""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import torch
from torch import nn


class SACActor(nn.Module):
    """A d3rlpy SAC policy's deterministic action: the observation scaler, then the squashed mean."""

    def __init__(self, algo) -> None:
        super().__init__()
        self.policy = algo.impl.modules.policy
        self.scaler = algo.config.observation_scaler

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy(self.scaler.transform(features)).squashed_mu


def export_onnx(module: nn.Module, inputs: int, path: Path) -> Path:
    """Write ``module`` (rows × ``inputs`` float32 → rows × outputs) as ONNX with a dynamic row count."""
    module = module.eval()
    example = torch.zeros(2, inputs)
    rows = torch.export.Dim("rows")
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the exporter logs each pass and the optional ops it skips
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module,
                (example,),
                dynamo=True,
                dynamic_shapes=({0: rows},),
                input_names=["features"],
                output_names=["output"],
                verbose=False,
            )
        program.save(str(path))
    finally:
        quiet.setLevel(level)
    return path
