"""Direct's correction as the program it is written as (policy.pt2, policy.onnx): float32 features →
float32 (Δβ, Δα), computed in float64 inside.

The same function as :meth:`learners.direct_model.ForwardCorrection.forward` (to 1e-12, tested), in
whole-matrix ops (:mod:`learners.matrix_ops`): the inputs' standardization folded into the first
layers, the columns it reads taken by matrix products, the 2 × 2 inverse in closed form. At batch 1,
where a node costs about the same whatever it computes, that is what an exported law's latency is
(docs/benchmarks.md).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from learners.direct_model import FRAME, ForwardCorrection
from learners.matrix_ops import guarded, matrix

SPEED, SIN_BETA, COS_THETA, SIN_THETA = 0, 1, 3, 4
"""FRAME's columns"""


def _standardized(layer: nn.Linear, mean: torch.Tensor, std: torch.Tensor, width: int) -> nn.Linear:
    """``layer`` of z = (phi[:, FRAME:] − mean) / std as a layer of phi itself (zero on FRAME)."""
    weight = layer.weight.detach() / std
    folded = nn.Linear(width, weight.shape[0]).double()
    with torch.no_grad():
        folded.weight.zero_()
        folded.weight[:, len(FRAME) :] = weight
        folded.bias.copy_(layer.bias.detach() - weight @ mean)
    return folded


class ExportedCorrection(nn.Module):
    """float32 features → float32 (Δβ, Δα) of a trained :class:`ForwardCorrection` (a snapshot)."""

    def __init__(self, module: ForwardCorrection) -> None:
        super().__init__()
        width, mean, std = len(FRAME) + len(module.z_mean), module.z_mean.double(), module.z_std.double()
        self.linear = None if module.linear is None else _standardized(module.linear, mean, std, width)
        self.mlp = None
        if module.mlp is not None:
            layers = list(copy.deepcopy(module.mlp))
            self.mlp = nn.Sequential(_standardized(layers[0], mean, std, width), *layers[1:]).double()
        self.floor = module.speed_floor
        fixed, gr, cm = module.fixed_gains, module.gain_range, module.coupling_max
        ka, kb = module.k_a, module.k_b
        # the six raw outputs: Δb (scaled), log of G's two scales, G's two couplings (none: G = I)
        self.register_buffer("log_scale", matrix(6, {} if fixed else {(2, 0): -gr, (3, 1): -gr}, 2))
        self.register_buffer("coupling", matrix(6, {} if fixed else {(4, 0): cm, (5, 1): cm}, 2))
        bs = module.b_scale.double()
        self.register_buffer("b_scale", matrix(6, {(0, 0): float(bs[0]), (1, 1): float(bs[1])}, 2))
        # D⁻¹'s diagonal [1/k_a, 1/(k_b V_g)] from 1/V_g
        self.register_buffer("q_gain", matrix(1, {(0, 1): 1 / kb}, 2))
        self.register_buffer("q_one", torch.tensor([1 / ka, 0.0], dtype=torch.float64))
        # G⁻¹D⁻¹ row-major = [a₀, −c₀a₁, −c₁a₀, a₁] / (1 − c₀c₁), a = [1/(s₀d₁), 1/(s₁d₂)]
        self.register_buffer(
            "pairs", matrix(2, {(0, 0): 1, (1, 1): 1, (0, 2): 1, (1, 3): 1}, 4)
        )  # [y₀, y₁, y₀, y₁]
        self.register_buffer("w_c", matrix(2, {(0, 1): -1, (1, 2): -1}, 4))
        self.register_buffer("w_one", torch.tensor([1.0, 0, 0, 1], dtype=torch.float64))
        self.register_buffer("diagonal", matrix(2, {(0, 0): 1, (1, 3): 1}, 4))
        # (W − D⁻¹) Rᵀ, Rᵀ = [[c, s], [−s, c]]: eight products summed in pairs
        products = [(0, COS_THETA, 1, 0), (1, SIN_THETA, -1, 0), (0, SIN_THETA, 1, 1), (1, COS_THETA, 1, 1)]
        products += [(w + 2, cs, sign, out + 2) for w, cs, sign, out in products]
        pick_w = {(w, k): 1 for k, (w, *_) in enumerate(products)}
        pick_cs = {(cs, k): 1 for k, (_, cs, *_) in enumerate(products)}
        self.register_buffer("pick_w", matrix(4, pick_w, 8))
        self.register_buffer("pick_cs", matrix(width, pick_cs, 8))
        self.register_buffer(
            "sum_alpha", matrix(8, {(k, o): s for k, (_, _, s, o) in enumerate(products)}, 4)
        )
        # b_m = V (V [0, sin β / l_r] + [−drag, 0]) = [−drag V, V² sin β / l_r]
        self.register_buffer("sin_beta", matrix(width, {(SIN_BETA, 1): 1 / module.l_r}, 2))
        self.register_buffer("drag", torch.tensor([-module.drag, 0.0], dtype=torch.float64))
        # −W b: [b₀, b₁, b₀, b₁] (pairs) times W's entries, summed per row
        self.register_buffer("sum_beta", matrix(4, {(0, 0): -1, (1, 0): -1, (2, 1): -1, (3, 1): -1}, 2))

    def forward(self, phi: torch.Tensor) -> torch.Tensor:
        return self.in_float64(phi.double()).float()

    def in_float64(self, p: torch.Tensor) -> torch.Tensor:
        """(Δβ, Δα) of float64 features, before the float32 the file gives."""
        parts = [part(p) for part in (self.linear, self.mlp) if part is not None]
        raw = parts[0] if len(parts) == 1 else parts[0] + parts[1]
        squashed = torch.tanh(raw)
        inverse_scale, coupling = torch.exp(squashed @ self.log_scale), squashed @ self.coupling
        det = 1.0 / (1.0 - coupling.prod(dim=1, keepdim=True))
        speed = p[:, :1]
        q = (1.0 / guarded(speed, self.floor)) @ self.q_gain + self.q_one
        w = ((inverse_scale * q) @ self.pairs) * (coupling @ self.w_c + self.w_one) * det
        alpha = (((w - q @ self.diagonal) @ self.pick_w) * (p @ self.pick_cs)) @ self.sum_alpha
        b_m = speed * (speed * (p @ self.sin_beta) + self.drag)
        beta = (w * ((b_m + raw @ self.b_scale) @ self.pairs)) @ self.sum_beta + q * b_m
        return torch.cat([beta, alpha], dim=1)
