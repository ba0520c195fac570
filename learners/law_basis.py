"""The basis every exported law computes u from: the state columns it reads, the sines and cosines
of β and θ = ψ + β, the guarded inverses, v, and the products of those columns its terms need."""

from __future__ import annotations

import torch
from torch import nn

from collectors.control.corrections import CorrectionFileError
from collectors.control.features import MEASURED, MEASURED_START
from learners.matrix_ops import Monomials, guarded, matrix

BASIS = ("sin_beta", "sin_theta", "cos_beta", "cos_theta")
"""the law's basis after the state columns it reads (V, ψ, β, then the measured signals it uses),
before the state columns' guarded inverses (``inv_V`` the first) and v"""

FEATURE_TERMS: dict[str, tuple[str, ...]] = {
    "one": (),
    "V": ("V",),
    "V_sin_beta": ("V", "sin_beta"),
    "V2_sin_beta": ("V", "V", "sin_beta"),
    **{name: (name,) for name in ("sin_beta", "cos_beta", "cos_theta", "sin_theta", "v_1", "v_2")},
    "cos_theta_over_V": ("cos_theta", "inv_V"),
    "sin_theta_over_V": ("sin_theta", "inv_V"),
    "V_yaw_rate": ("V", "yaw_rate"),
    **{name: (name,) for name in MEASURED},
}
"""each exportable feature (collectors.control.features.FEATURES) as a product of basis columns"""


class LawBasis(nn.Module):
    """The products of basis columns a law sums, from rows of ``columns`` state columns and v: the
    state columns read are taken at once (a NaN lag slot stays out), then β and θ = ψ + β give their
    sines and cosines, every column read its inverse guarded at ±``floor`` (V's is the law's 1/V; one
    guard for all of them saves slicing V out), with ``ratio`` each column over its guarded self
    (``ratio_V`` = V / V_g: 1 but inside the guard), and the products are :class:`Monomials`."""

    def __init__(
        self,
        floor: float,
        names: tuple[str, ...],
        terms: list[tuple[str, ...]],
        columns: int,
        ratio: bool = False,
    ) -> None:
        super().__init__()
        self.floor, self.ratio = floor, ratio
        measured = [m for m in MEASURED if any(m in FEATURE_TERMS[n] for n in names)]
        state = [3, 2, 4, *(MEASURED_START + MEASURED.index(m) for m in measured)]
        if max(state) >= columns:
            raise CorrectionFileError(
                f"the correction reads measured signals ({', '.join(measured)}) this log's states lack"
            )
        width = len(state)
        order = [
            "V",
            "psi",
            "beta",
            *measured,
            *BASIS,
            "inv_V",
            *(f"inv_{i}" for i in range(1, width)),
            *(("ratio_V", *(f"ratio_{i}" for i in range(1, width))) if ratio else ()),
            "v_1",
            "v_2",
        ]
        self.index = {name: i for i, name in enumerate(order)}
        self.register_buffer("state", torch.tensor(state))
        self.register_buffer("angles", matrix(width, {(2, 0): 1, (1, 1): 1, (2, 1): 1}, 2))  # β, ψ + β
        self.products: dict[tuple[int, ...], int] = {}
        for factors in terms:
            self.products.setdefault(self.key(factors), len(self.products))
        self.monomials = Monomials(len(order), list(self.products))

    def key(self, factors: tuple[str, ...]) -> tuple[int, ...]:
        """a product's basis columns, in order"""
        return tuple(sorted(self.index[f] for f in factors))

    def column(self, factors: tuple[str, ...]) -> int:
        """the output column of the product of ``factors``"""
        return self.products[self.key(factors)]

    def weights(self, terms: list[tuple[int, float, tuple[str, ...]]], outputs: int) -> torch.Tensor:
        """The matrix that sums ``terms`` (output, coefficient, factors) of the products."""
        entries: dict[tuple[int, int], float] = {}
        for i, coefficient, factors in terms:
            entries[self.column(factors), i] = entries.get((self.column(factors), i), 0.0) + float(
                coefficient
            )
        return matrix(len(self.products), entries, outputs)

    def forward(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        state = x.index_select(1, self.state)
        angles = state @ self.angles
        inverse = 1.0 / guarded(state, self.floor)
        ratio = [state * inverse] if self.ratio else []
        basis = [state, torch.sin(angles), torch.cos(angles), inverse, *ratio, v]
        return self.monomials(torch.cat(basis, dim=1))
