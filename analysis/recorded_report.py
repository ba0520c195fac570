"""The report's section on a recorded plant (a real car's imported log): offline scores only.

On the steps every learner held out, each controller's one-step LFBL loss and k-step open-loop
position error (:mod:`learners.offline`), drawn against speed and slip angle, as a (V, β) map of where
the best controller is still wrong, and the learned correction's terms Δβ(x), Δα(x) along the
held-out states.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from analysis.figures import color_of
from collectors.control.controller import LinearizingController, nominal_terms
from collectors.control.corrections import learned_controller
from collectors.control.features import correction_state
from learners.evaluate import controller_of, model_of
from learners.offline import affine_terms, offline_scores
from lfbl_data import Log
from lfbl_data.files import naming

SPEED_BINS = 8
SLIP_BINS = 8


def _bins(values: np.ndarray, count: int) -> np.ndarray:
    """Edges of ``count`` bins holding about equal numbers of steps."""
    edges = np.unique(np.quantile(values, np.linspace(0, 1, count + 1)))
    return edges if len(edges) > 1 else np.array([values.min(), values.max() + 1e-9])


def _bin_of(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The bin of each value (the outer bins take what lies beyond the edges)."""
    return np.clip(np.digitize(values, edges[1:-1]), 0, len(edges) - 2)


def _binned(values: np.ndarray, by: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(bin centres, mean of ``values`` per bin)."""
    index = _bin_of(by, edges)
    means = np.array(
        [np.nanmean(values[index == i]) if (index == i).any() else np.nan for i in range(len(edges) - 1)]
    )
    return 0.5 * (edges[1:] + edges[:-1]), means


def correction_terms(controller: LinearizingController, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The correction's (Δβ(x), Δα(x)) as the controller acts: its affine terms minus the nominal
    model's (exact for a structured correction; a residual's value and slopes at v = 0)."""
    offset, gain, _ = nominal_terms(x, controller.model, controller.config.speed_floor)
    acting_offset, acting_gain = affine_terms(controller, x)
    return acting_offset - offset, acting_gain - gain


def build_recorded_section(
    logs: dict[str, Log], learners: dict[str, Path], heldout_of, out: Path
) -> tuple[dict, dict[str, Path]]:
    """Metrics and figures of the first recorded log; ``heldout_of(log)`` gives its common held-out steps."""
    name, log = next(((n, g) for n, g in logs.items() if g.plant_kind == "recorded"), (None, None))
    if log is None:
        return {}, {}
    heldout = heldout_of(log)
    model, config = model_of(log), controller_of(log)
    controllers = {"nominal": LinearizingController(model, config)}
    controllers |= {
        n: learned_controller(model, config, path, plant="recorded", measured=True)
        for n, path in learners.items()
    }
    scores, losses = offline_scores(controllers, heldout, log.episodes, log.dt)
    x = correction_state(heldout)  # x first, then what a correction may also read (measured signals)
    best = min(losses, key=lambda n: np.nanmean(losses[n]))
    figures = {
        "recorded_loss": loss_figure(losses, x, best, out / "recorded_loss.png"),
        "recorded_correction": correction_figure(controllers, x, out / "recorded_correction.png"),
    }
    metrics = {
        "log": name,
        "best": best,
        **scores,
        "still_wrong": still_wrong(losses[best], x),
        "speed_range": [float(x[:, 3].min()), float(x[:, 3].max())],
    }
    return metrics, figures


def still_wrong(loss: np.ndarray, x: np.ndarray, top: int = 3) -> list[dict]:
    """The (V, β) cells where ``loss`` is highest, with their share of the total."""
    speed_edges, slip_edges = _bins(x[:, 3], 4), _bins(x[:, 4], 4)
    i, j = _bin_of(x[:, 3], speed_edges), _bin_of(x[:, 4], slip_edges)
    finite = np.isfinite(loss)
    # numpy's bincount sums in the steps' order: the same digits on any machine (a multithreaded
    # group-by's sums depend on how its threads split the rows)
    cell = (i * 4 + j)[finite]
    sums = np.bincount(cell, weights=loss[finite], minlength=16)
    counts = np.bincount(cell, minlength=16)
    means = np.where(counts > 0, sums / np.maximum(counts, 1), -np.inf)
    total = float(loss[finite].sum()) or 1.0
    rows = []
    for c in np.argsort(-means, kind="stable")[: min(top, int((counts > 0).sum()))]:
        ci, cj = divmod(int(c), 4)
        rows.append(
            {
                "speed": [float(speed_edges[ci]), float(speed_edges[ci + 1])],
                "slip": [float(slip_edges[cj]), float(slip_edges[cj + 1])],
                "mean_loss": float(means[c]),
                "share": float(sums[c] / total),
                "steps": int(counts[c]),
            }
        )
    return rows


def loss_figure(losses: dict[str, np.ndarray], x: np.ndarray, best: str, path: Path) -> Path:
    """Held-out loss against speed and slip angle per controller, and the best one's (V, β) map."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    order = [n for n in losses if n != "nominal"]
    for ax, column, label, count in (
        (axes[0], 3, "speed V [m/s]", SPEED_BINS),
        (axes[1], 4, "slip angle β [rad]", SLIP_BINS),
    ):
        edges = _bins(x[:, column], count)
        for name, loss in losses.items():
            centres, means = _binned(loss, x[:, column], edges)
            ax.semilogy(centres, means, "o-", color=color_of(name, order), label=name, lw=1.6)
        ax.set_xlabel(label)
        ax.set_ylabel("held-out one-step LFBL loss")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    axes[0].set_title("loss against speed (equal-count bins)")
    axes[1].set_title("loss against slip angle")
    speed_edges, slip_edges = _bins(x[:, 3], 6), _bins(x[:, 4], 6)
    grid = np.full((len(slip_edges) - 1, len(speed_edges) - 1), np.nan)
    i, j = _bin_of(x[:, 3], speed_edges), _bin_of(x[:, 4], slip_edges)
    for a in range(grid.shape[0]):
        for b in range(grid.shape[1]):
            cell = losses[best][(j == a) & (i == b)]
            if np.isfinite(cell).any():
                grid[a, b] = np.nanmean(cell)
    mesh = axes[2].pcolormesh(speed_edges, slip_edges, np.log10(grid), cmap="magma", shading="flat")
    fig.colorbar(mesh, ax=axes[2], label="log₁₀ mean loss")
    axes[2].set_xlabel("speed V [m/s]")
    axes[2].set_ylabel("slip angle β [rad]")
    axes[2].set_title(f"where {best} is still wrong")
    fig.tight_layout()
    with naming(path):
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


TERM_NAMES = (
    "Δβ₁ (a) [m/s²]",
    "Δβ₂ (β̇) [rad/s]",
    "Δα₁₁ [1]",
    "Δα₁₂ [1]",
    "Δα₂₁ [rad·s/m]",
    "Δα₂₂ [rad·s/m]",
)
"""The six terms and their units (α's first row maps v [m/s²] to a, its second to β̇ [rad/s])."""


def correction_figure(controllers: dict[str, LinearizingController], x: np.ndarray, path: Path) -> Path:
    """Each learned correction's six terms along the held-out states, against speed."""
    learned = {n: c for n, c in controllers.items() if n != "nominal"}
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
    rng = np.random.default_rng(0)
    shown = np.sort(rng.choice(len(x), size=min(len(x), 1500), replace=False))
    order = list(learned)
    for name, controller in learned.items():
        d_offset, d_gain = correction_terms(controller, x[shown])
        terms = np.c_[d_offset, d_gain.reshape(len(shown), 4)]
        for k, ax in enumerate(axes.flat):
            ax.plot(x[shown, 3], terms[:, k], ".", ms=2.5, alpha=0.6, color=color_of(name, order), label=name)
    for k, ax in enumerate(axes.flat):
        ax.set_title(TERM_NAMES[k])
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("speed V [m/s]")
    if learned:
        axes[0, 0].legend(fontsize=8, markerscale=4)
    fig.suptitle("the learned corrections' terms at the held-out states (0: the nominal model)")
    fig.tight_layout()
    with naming(path):
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def recorded_markdown(m: dict) -> list[str]:
    lines = [
        f"## Recorded car: offline scores (log `{m['log']}`, {m['heldout_steps']:,} held-out steps)",
        "",
        f"No simulator: each controller is scored by the virtual input it implies for the logged input "
        f"(docs/recorded.md). Speeds {m['speed_range'][0]:.1f}–{m['speed_range'][1]:.1f} m/s.",
        "",
        f"| controller | held-out one-step LFBL loss | loss cut vs nominal | per-episode median (std) | "
        f"10 %-trimmed mean | {m['open_loop_steps']}-step open-loop position error [m] |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, loss in m["heldout_loss"].items():
        cut = "—" if name == "nominal" else f"{100 * m['loss_cut'][name]:.1f} %"
        if name != "nominal" and m["loss_cut"][name] < 0:
            cut = f"{1 - m['loss_cut'][name]:.3g}× the nominal's: **worse than nominal**"
        spread = m.get("episode_loss", {}).get(name)
        one = len(m.get("heldout_episodes", ())) == 1  # one episode: no spread to measure
        std = "one episode" if one else f"{spread['std']:.1e}" if spread else ""
        episodes = (
            f"{spread['median']:.3e} ({std}) | {spread['step_trimmed_mean']:.3e}" if spread else "— | —"
        )
        lines.append(f"| {name} | {loss:.3e} | {cut} | {episodes} | {m['open_loop_error'][name]:.4f} |")
    if "heldout_episodes" in m:
        lines += ["", f"Held-out episodes: {', '.join(map(str, m['heldout_episodes']))}."]
    if "floor_loss" in m:
        lines += [
            "",
            f"Floor: no controller's loss goes below {m['floor_loss']:.3e} on these steps "
            f"({m['floor_loss'] / m['heldout_loss']['nominal']:.2f}× the nominal's): the part of each step "
            "no virtual input produces, where the positions and the velocities disagree.",
        ]
    lines += ["", f"Where `{m['best']}` is still most wrong (mean loss per speed × slip cell):", ""]
    for cell in m["still_wrong"]:
        speed, slip = cell["speed"], cell["slip"]
        lines.append(
            f"- V {speed[0]:.1f}–{speed[1]:.1f} m/s, β {slip[0]:+.3f}…{slip[1]:+.3f} rad: mean loss "
            f"{cell['mean_loss']:.2e}, {100 * cell['share']:.0f} % of the total over {cell['steps']} steps"
        )
    return [
        *lines,
        "",
        "![recorded loss](recorded_loss.png)",
        "",
        "![recorded correction](recorded_correction.png)",
        "",
    ]
