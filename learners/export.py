"""Learned models as files the collectors load without learner code: torch.export and ONNX.

Every model is written twice: as a ``torch.export`` program (``.pt2``, loaded with
``torch.export.load``; the collectors' default, bit for bit the module that was trained) and as ONNX
(the same exporter's graph, run by ``onnxruntime``: no torch needed where it runs). Both compute the
same function (tested). TorchScript (``torch.jit``), which the project wrote before torch deprecated
it, is no longer written; an old ``.pt`` file still loads.
"""

from __future__ import annotations

import contextlib
import copy
import errno
import io
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

from lfbl_data.files import naming


class SACActor(nn.Module):
    """A d3rlpy SAC policy's deterministic action, on the CPU whatever device SAC trained on: the
    observation standardization (d3rlpy's (x − mean) / (std + eps)), then the squashed mean."""

    def __init__(self, algo) -> None:
        super().__init__()
        self.policy = copy.deepcopy(algo.impl.modules.policy).cpu().eval()
        scaler = algo.config.observation_scaler
        self.register_buffer("mean", torch.as_tensor(scaler.mean, dtype=torch.float32))
        self.register_buffer("scale", torch.as_tensor(scaler.std, dtype=torch.float32) + scaler.eps)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy((features - self.mean) / self.scale).squashed_mu


@contextlib.contextmanager
def torch_write(path: Path | str) -> Iterator[None]:
    """Writes by torch (checkpoints, torch.export programs, ONNX): torch's C++ file writer reports a write the
    disk refused (full, a file-size limit) as a RuntimeError; here it is the OSError it is, naming the
    file, which every command reports as one line."""
    try:
        with naming(path):  # onnx's save names no file
            yield
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0][:100] if str(err).strip() else type(err).__name__
        raise OSError(errno.EIO, f"torch could not finish writing the file ({first})", str(path)) from None


def export_program(module: nn.Module, inputs: int, path: Path) -> Path:
    """Write ``module`` (rows × ``inputs`` float32 → rows × outputs) as a ``torch.export`` program
    with a dynamic row count (``.pt2``)."""
    program = torch.export.export(
        module.eval(), (torch.zeros(2, inputs),), dynamic_shapes=({0: torch.export.Dim("rows")},)
    )
    with torch_write(path):
        torch.export.save(program, str(path))
    return path


def export_onnx(module: nn.Module, inputs: int, path: Path) -> Path:
    """Write ``module`` (rows × ``inputs`` float32 → rows × outputs) as ONNX with a dynamic row count."""
    return export_onnx_inputs(module, (torch.zeros(2, inputs),), ["features"], path)


def export_onnx_inputs(
    module: nn.Module, examples: tuple, names: list[str], path: Path, output: str = "output"
) -> Path:
    """Write ``module`` of the example inputs (each rows × columns, one row count) as ONNX whose inputs
    are ``names`` and whose row count is dynamic."""
    module = module.eval()
    rows = torch.export.Dim("rows")
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the exporter logs each pass and the optional ops it skips
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                module,
                examples,
                dynamo=True,
                dynamic_shapes=tuple({0: rows} for _ in examples),
                input_names=names,
                output_names=[output],
                verbose=False,
            )
        with torch_write(path):
            program.save(str(path))
    finally:
        quiet.setLevel(level)
    return path
