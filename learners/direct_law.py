"""A direct correction's whole law in few nodes: u = W (Rᵀ v − b_m − Δb), one float64 graph.

A direct program (:class:`learners.direct_export.ExportedCorrection`, the ``policy.pt2`` a direct run
writes) gives (Δβ, Δα): its inverse model minus the nominal law's. The generic law
(:class:`learners.law_export.Law`) adds them back to the nominal law, so its graph subtracts what it
then adds, guards the speed twice and rounds through float32 four times (73 nodes). Read from the
program's own weights, the same inverse model is 40 nodes, with the law's basis shared: the network's
first layers take the basis products directly (the feature selection folded into them), W = G⁻¹ D⁻¹
in closed form, and inside the V → 0 guard one term gives back what the nominal law's closed form
does there. The network's inputs are rounded to float32 as the program reads them; its outputs'
rounding is left out, so write_law checks the result against the Python controller like any law
(about 1e-7 of the terms on the tyre car's logs).
"""

from __future__ import annotations

import re

import torch
from torch import nn
from torch.nn import functional

from learners.direct_export import SIN_BETA
from learners.law_basis import FEATURE_TERMS, LawBasis
from learners.matrix_ops import matrix

WEIGHTS = ("log_scale", "coupling", "b_scale", "q_gain", "q_one", "sin_beta", "drag")
"""the buffers of a direct program this law reads (besides its layers)"""


def _mlp_layers(state: dict[str, torch.Tensor]) -> list[str]:
    """The program's MLP weights (``mlp.0.weight``, ``mlp.2.weight``, …) in their order."""
    names = [k for k in state if re.fullmatch(r"mlp\.\d+\.weight", k)]
    return sorted(names, key=lambda k: int(k.split(".")[1]))


def direct_program(correction: dict) -> dict[str, torch.Tensor] | None:
    """The weights of ``correction``'s policy if it is a direct program this law can read (its
    buffers by name, its layers ``linear`` and ``mlp.0, mlp.2, …`` with tanh between, unscaled
    actions), else None: the law is then the generic one."""
    if correction["kind"] != "structured-policy" or any(float(s) != 1.0 for s in correction["action_scale"]):
        return None
    state = dict(correction["module"].state_dict())
    layers = [int(k.split(".")[1]) for k in _mlp_layers(state)]
    if not all(k in state for k in WEIGHTS) or layers != list(range(0, 2 * len(layers), 2)):
        return None
    if not layers and "linear.weight" not in state:
        return None
    return state


class DirectLaw(nn.Module):
    """u(x, v) of a direct program's weights ``state`` (:func:`direct_program`) read through the
    features ``names``, for the model the program was fitted for (its constants are in ``state``)."""

    def __init__(self, state: dict[str, torch.Tensor], names: tuple[str, ...], floor: float, columns: int):
        super().__init__()
        w = {k: v.double() for k, v in state.items()}
        inv_ka, inv_kb = float(w["q_one"][0]), float(w["q_gain"][0, 1])
        inv_l_r, drag = float(w["sin_beta"][SIN_BETA, 1]), -float(w["drag"][0])
        # q = D⁻¹'s diagonal [1/k_a, 1/(k_b V_g)]
        # y = Rᵀ v − b_m = [c v₁ + s v₂ + drag V, −s v₁ + c v₂ − V² sin β / l_r]
        q_terms = [(0, inv_ka, ()), (1, inv_kb, ("inv_V",))]
        y_terms = [(0, 1.0, ("cos_theta", "v_1")), (0, 1.0, ("sin_theta", "v_2")), (0, drag, ("V",))]
        y_terms += [(1, -1.0, ("sin_theta", "v_1")), (1, 1.0, ("cos_theta", "v_2"))]
        y_terms += [(1, -inv_l_r, ("V", "V", "sin_beta"))]
        # the nominal law's slip rate drift is −V sin β / (k_b l_r) at every speed, the program's nominal
        # part −V² sin β / (k_b l_r V_g): the controller adds the program's (Δβ, Δα) to the former, so
        # inside the V → 0 guard its u is the program's inverse plus (V / V_g − 1) V sin β / (k_b l_r)
        guard_terms = [
            (1, inv_kb * inv_l_r, ("V", "sin_beta", "ratio_V")),
            (1, -inv_kb * inv_l_r, ("V", "sin_beta")),
        ]
        features = [FEATURE_TERMS[n] for n in names]
        terms = [f for *_, f in q_terms + y_terms + guard_terms] + features
        self.basis = LawBasis(floor, names, terms, columns, ratio=True)
        self.register_buffer("q", self.basis.weights(q_terms, 2))
        self.register_buffer("guard", self.basis.weights(guard_terms, 2))
        # the network's first layers on the products: phi = products @ take, so W phi = (W takeᵀ) products
        take = self.basis.weights([(f, 1.0, factors) for f, factors in enumerate(features)], len(names))
        layers = _mlp_layers(w)
        self.layers = len(layers)
        for i, k in enumerate(layers):
            weight = w[k] @ take.T if i == 0 else w[k]
            self.register_buffer(f"mlp{i}_weight", weight)
            self.register_buffer(f"mlp{i}_bias", w[k.replace("weight", "bias")])
        self.linear = "linear.weight" in w
        if self.linear:  # its bias carries the MLP's last one: the last layer's Gemm adds the two parts
            self.register_buffer("linear_weight", w["linear.weight"] @ take.T)
            last = w[layers[-1].replace("weight", "bias")] if layers else 0.0
            self.register_buffer("linear_bias", w["linear.bias"] + last)
        for name in ("log_scale", "coupling"):
            self.register_buffer(name, w[name])
        # y' = Rᵀ v − b_m − Δb from [products, raw] at once
        self.register_buffer("y", torch.cat([self.basis.weights(y_terms, 2), -w["b_scale"]]))
        self.register_buffer("swap", matrix(2, {(0, 1): 1, (1, 0): 1}, 2))
        self.float32_features = True
        """round the network's inputs to float32, as the program does (False: float64 throughout)"""

    def train(self, mode: bool = True) -> DirectLaw:
        return self

    def raw(self, products: torch.Tensor) -> torch.Tensor:
        """The network's six outputs: its linear part plus its MLP (the sum the last layer's Gemm)."""
        linear = None
        if self.linear:
            linear = functional.linear(products, self.linear_weight, self.linear_bias)
        h = products
        for i in range(self.layers):
            weight, bias = getattr(self, f"mlp{i}_weight"), getattr(self, f"mlp{i}_bias")
            if i < self.layers - 1:
                h = torch.tanh(functional.linear(h, weight, bias))
            elif linear is not None:
                return torch.addmm(linear, h, weight.T)
            else:
                return functional.linear(h, weight, bias)
        return linear

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        products = self.basis(x, v)
        # the network reads float32 features, as the program does (else it amplifies their rounding)
        raw = self.raw(products.float().double() if self.float32_features else products)
        squashed = torch.tanh(raw)
        # W = G⁻¹ D⁻¹ = [[a₀, −c₀ a₁], [−c₁ a₀, a₁]] / (1 − c₀c₁), a = D⁻¹'s diagonal / G's scales
        a = torch.exp(squashed @ self.log_scale) * (products @ self.q)
        c = squashed @ self.coupling
        e = a * (torch.cat([products, raw], dim=1) @ self.y)  # [a₀ y₀, a₁ y₁] of y = Rᵀ v − b
        inverse = (e - c * (e @ self.swap)) / (1.0 - c.prod(dim=1, keepdim=True))
        return torch.addmm(inverse, products, self.guard)  # + the guard's share, in one Gemm


def direct_law(floor: float, correction: dict, columns: int) -> DirectLaw | None:
    """The few-node law of a direct correction (None: not a direct program, use the generic law).
    The program's own constants (k_a, k_b, l_r, drag) are used: write_law's check against the
    Python controller catches a program fitted for another model than the log's."""
    state = direct_program(correction)
    return None if state is None else DirectLaw(state, tuple(correction["features"]), floor, columns)
