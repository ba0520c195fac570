"""Small graphs for batch-1 calls: row-wise arithmetic as a few whole-matrix ops.

An exported graph runs at batch 1 in about 0.4–0.9 µs a node whatever the node computes (onnxruntime
on one core; docs/benchmarks.md), and torch's exporter turns every column taken (``x[:, 3]``) and every
``torch.stack`` into nodes of their own (Gather, Unsqueeze, Concat): the direct law's first graph had
169 nodes, 77 of them that plumbing. Here a column taken, a sign and a sum of columns are one matrix
product by a constant (:func:`matrix`), and products of columns are :class:`Monomials`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def matrix(rows: int, entries: dict[tuple[int, int], float], columns: int) -> torch.Tensor:
    """A float64 ``rows × columns`` matrix of zeros but ``entries`` ((row, column) → value): ``y @``
    it takes, signs and sums y's columns."""
    out = torch.zeros(rows, columns, dtype=torch.float64)
    for (i, j), value in entries.items():
        out[i, j] += value
    return out


class Monomials(nn.Module):
    """Products of a basis' columns: column j of the output is Π_k basis[:, terms[j][k]] (1 for the
    empty term), computed as Π_k (basis @ L_k + c_k): a matrix product with its sum (one Gemm) and a product
    per factor, whatever the number of terms."""

    def __init__(self, width: int, terms: Sequence[tuple[int, ...]]) -> None:
        super().__init__()
        degree = max(1, *(len(t) for t in terms))
        for k in range(degree):
            take = {(t[k], j): 1.0 for j, t in enumerate(terms) if k < len(t)}
            one = torch.tensor([0.0 if k < len(t) else 1.0 for t in terms], dtype=torch.float64)
            self.register_buffer(f"take{k}", matrix(width, take, len(terms)))
            self.register_buffer(f"one{k}", one)
        self.offsets = [any(len(t) <= k for t in terms) for k in range(degree)]
        """whether factor k adds a constant (a term of k factors or fewer): else no sum is exported"""

    def forward(self, basis: torch.Tensor) -> torch.Tensor:
        out = None
        for k, offset in enumerate(self.offsets):
            take = getattr(self, f"take{k}")
            factor = (
                torch.addmm(getattr(self, f"one{k}"), basis, take) if offset else basis @ take
            )  # one Gemm
            out = factor if out is None else out * factor
        return out


def guarded(speed: torch.Tensor, floor: float) -> torch.Tensor:
    """V, or ±floor where |V| < floor, +floor at 0 (collectors.control.controller.guarded_speed), in
    three nodes: min(V, −floor) below 0, max(V, floor) from 0 up."""
    return torch.where(speed < 0, speed.clamp(max=-floor), speed.clamp(min=floor))
