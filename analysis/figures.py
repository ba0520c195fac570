"""The report's figures (matplotlib, Agg): one function per figure, each writing one PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import polars as pl

from lfbl_data import Log, lfbl_loss
from lfbl_data.files import naming
from lfbl_data.schema import columns

COLORS = {"plan": "0.35", "nominal": "tab:red", "oracle": "tab:green"}
# The oracle is drawn wide and pale underneath, so a learner that matches it stays visible on top.
STYLE = {"oracle": {"lw": 4.0, "alpha": 0.45, "zorder": 1}}
LEARNED = ["tab:blue", "tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:cyan", "tab:olive"]


def color_of(name: str, order: list[str]) -> str:
    if name in COLORS:
        return COLORS[name]
    return LEARNED[order.index(name) % len(LEARNED)] if name in order else "tab:gray"


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    with naming(path):
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def paths_figure(replays: dict[str, Log], out: Path, title: str) -> Path:
    """The paper's Fig. 2/3: the planned path and each controller's driven path, start and goal."""
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    learned = [n for n in replays if n not in COLORS]
    first = next(iter(replays.values()))
    plan = first.steps.select("xi_ref.p_x", "xi_ref.p_y").to_numpy()
    goal = first.episodes.select("goal.p_x", "goal.p_y").to_numpy()[0]
    ax.plot(*np.vstack([plan, goal]).T, "--", color=COLORS["plan"], lw=1.8, label="planned", zorder=5)
    for name, log in replays.items():
        driven = np.vstack(
            [
                log.steps.select("x.p_x", "x.p_y").to_numpy(),
                log.episodes.select("final.x.p_x", "final.x.p_y").to_numpy(),
            ]
        )
        ax.plot(*driven.T, color=color_of(name, learned), label=name, **{"lw": 1.6, **STYLE.get(name, {})})
    x0 = first.steps.select(columns("x")).to_numpy()[0]
    ax.plot(*x0[:2], "ko", ms=7, label="start")
    heading = x0[2] + x0[4]
    ax.annotate(
        "",
        xy=x0[:2] + 0.6 * np.array([np.cos(heading), np.sin(heading)]),
        xytext=x0[:2],
        arrowprops={"arrowstyle": "->", "lw": 1.8},
    )
    ax.plot(*goal, marker="*", color="gold", mec="k", ms=15, ls="none", label="goal")
    ax.set_xlabel("p_x [m]")
    ax.set_ylabel("p_y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    return _save(fig, out)


def step_loss_figure(replays: dict[str, Log], out: Path, title: str) -> Path:
    """Per-step LFBL loss ‖B̄v − H‖² along the replayed episode, per controller (log scale)."""
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    learned = [n for n in replays if n not in COLORS]
    for name, log in replays.items():
        loss = lfbl_loss(log.steps, log.episodes, log.dt)
        style = {"lw": 1.3, **STYLE.get(name, {})}
        ax.semilogy(log.steps["t"].to_numpy(), loss, color=color_of(name, learned), label=name, **style)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel("LFBL loss ‖B̄v − H‖² per step [m², m²/s²]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(fig, out)


def learning_curves_figure(curves: dict[str, pl.DataFrame], nominal: float, oracle: float, out: Path) -> Path:
    """Held-out LFBL loss against gradient steps and against wall time, with nominal and oracle."""
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0), sharey=True)
    names = list(curves)
    for ax, x_name, label in (
        (axes[0], "step", "gradient steps"),
        (axes[1], "wall_seconds", "wall time [s]"),
    ):
        for name, frame in curves.items():
            ax.semilogy(
                frame[x_name], frame["heldout_loss"], "o-", ms=3, color=color_of(name, names), label=name
            )
        ax.axhline(nominal, color=COLORS["nominal"], ls=":", label="nominal")
        ax.axhline(oracle, color=COLORS["oracle"], ls=":", label="oracle")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("held-out LFBL loss (mean per step)")
    axes[1].legend(fontsize=8, loc="upper right")
    fig.suptitle("Learning curves")
    return _save(fig, out)


def seed_spread_figure(spread: dict[str, dict[str, dict]], out: Path) -> Path:
    """One panel per task: the open-loop gap closed per learner kind, a point per seed, the mean."""
    tasks = list(spread)
    width = max(len(kinds) for kinds in spread.values())
    fig, axes = plt.subplots(
        1, len(tasks), figsize=(0.6 + (1.0 + 1.2 * width) * len(tasks), 4.0), squeeze=False
    )
    for ax, task in zip(axes[0], tasks, strict=True):
        for i, s in enumerate(spread[task].values()):
            values = 100 * np.array(list(s["gap_closed"].values()))
            ax.plot(i + np.linspace(-0.08, 0.08, len(values)), values, "o", color=LEARNED[i % 7])
            ax.hlines(100 * s["mean"], i - 0.25, i + 0.25, color="k")
        ax.axhline(100, color=COLORS["oracle"], ls=":")
        ax.set_xticks(range(len(spread[task])), list(spread[task]))
        ax.set_xlim(-0.6, width - 0.4)
        ax.set_title(task)
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel("nominal-to-oracle gap closed, open loop [%]")
    axes[0][0].plot([], [], "k-", label="mean over seeds")
    axes[0][0].plot([], [], ":", color=COLORS["oracle"], label="oracle")
    axes[0][0].legend(fontsize=8, loc="best")
    fig.suptitle("Seed spread on every task")
    return _save(fig, out)


def preprocess_figure(curve: pl.DataFrame, tracking: pl.DataFrame, out: Path) -> Path:
    """The preprocessing net: its learning curve, and desired vs achieved acceleration in closed loop."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(10.0, 4.0))
    left.semilogy(curve["epoch"], curve["train_mse"], color="tab:blue", label="training")
    left.semilogy(curve["epoch"], curve["heldout_mse"], color="tab:orange", label="held out")
    left.axhline(curve["constant_mse"][0], color="0.4", ls=":", label="best constant predictor")
    left.set_xlabel("epoch")
    left.set_ylabel("pedal MSE (gas − brake)")
    left.set_title("Preprocessing net: learning curve")
    left.grid(alpha=0.3, which="both")
    left.legend(fontsize=8)
    t = np.append(tracking["hold"].to_numpy(), tracking.height) * 0.2  # the last hold's end too
    for name, color, width in (("desired", "0.3", 2.0), ("achieved", "tab:blue", 1.3)):
        values = tracking[name].to_numpy()
        right.step(t, np.append(values, values[-1]), where="post", color=color, lw=width, label=name)
    right.set_xlabel("time [s] (holds of 0.2 s, straight road)")
    right.set_ylabel("acceleration [Box2D units/s²]")
    right.set_title("Closed loop: commanded through the net")
    right.grid(alpha=0.3)
    right.legend(fontsize=8)
    return _save(fig, out)


def robustness_figure(trials: pl.DataFrame, out: Path) -> Path:
    """A sweep's final gap closed per setting: one point per seed, mean ± std, failed trials and trials
    stopped early counted."""
    settings = trials["setting"].unique(maintain_order=True).to_list()
    metrics = {"gap_closed_e1_return": "E1 return", "gap_closed_heldout_loss": "held-out LFBL loss"}
    height = 1.6 + 0.45 * len(settings)
    fig, axes = plt.subplots(1, 2, figsize=(12.0, height), sharey=True)
    for ax, (metric, title) in zip(axes, metrics.items(), strict=True):
        for i, setting in enumerate(settings):
            rows = trials.filter(pl.col("setting") == setting)
            ok = rows.filter(pl.col("status") == "ok")
            values = 100 * ok[metric].to_numpy()
            y = np.full(len(values), i) + np.linspace(-0.12, 0.12, len(values)) if len(values) > 1 else [i]
            if len(values):
                ax.plot(values, y[: len(values)], "o", color="tab:blue", ms=4, alpha=0.7)
                spread = values.std(ddof=1) if len(values) > 1 else 0.0
                ax.errorbar(values.mean(), i, xerr=spread, fmt="D", color="k", ms=5, capsize=4)
            failed = int((rows["status"] == "failed").sum())
            stopped = rows.height - ok.height - failed
            if failed or stopped:
                ax.annotate(
                    ", ".join(
                        [f"{failed} failed"] * bool(failed) + [f"{stopped} stopped early"] * bool(stopped)
                    ),
                    (1.0, i),
                    xycoords=("axes fraction", "data"),
                    xytext=(-4, 0),
                    textcoords="offset points",
                    ha="right",
                    va="center",
                    color="tab:red",
                    fontsize=8,
                )
        ax.axvline(0, color=COLORS["nominal"], ls=":", label="nominal")
        ax.axvline(100, color=COLORS["oracle"], ls=":", label="oracle")
        far = (100 * trials[metric].drop_nulls().abs()).max() > 1000  # would hide the other settings
        if far:
            ax.set_xscale("symlog", linthresh=100)
        scale = "\n(linear within ±100 %, log beyond)" if far else ""
        ax.set_xlabel(f"nominal-to-oracle gap closed, {title} [%]{scale}")
        ax.grid(alpha=0.3, axis="x")
    axes[1].plot([], [], "o", color="tab:blue", ms=4, label="one seed")
    axes[1].errorbar([], [], xerr=[], fmt="D", color="k", ms=5, capsize=4, label="mean ± std\nover seeds")
    axes[1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # outside: never on a point
    axes[0].set_yticks(range(len(settings)), settings, fontsize=8)
    axes[0].set_ylim(len(settings) - 0.5, -0.5)  # the first setting on top, every row clear of the edges
    fig.suptitle("Sweep robustness: final gap closed per setting")
    return _save(fig, out)


def coverage_figure(training: Log, episodes: dict[str, Log], out: Path) -> Path:
    """Where the training log's states lie in (V, β), and the states each evaluated episode visits
    (the oracle's replay of each task): a task's path outside the grey cloud is where a learner
    extrapolates."""
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    x = training.steps.select("x.V", "x.beta").to_numpy()
    ax.hist2d(x[:, 0], x[:, 1], bins=60, cmap="Greys", cmin=1)
    for i, (name, log) in enumerate(episodes.items()):
        path = log.steps.select("x.V", "x.beta").to_numpy()
        inside = covered_share(x, path)
        ax.plot(
            path[:, 0],
            path[:, 1],
            "-",
            color=LEARNED[i % len(LEARNED)],
            lw=1.6,
            label=f"{name}: {100 * inside:.0f} % of its steps in the data",
        )
        ax.plot(*path[-1], "o", color=LEARNED[i % len(LEARNED)], ms=5)
    ax.set_xlabel("speed V [m/s]")
    ax.set_ylabel("slip angle β [rad]")
    ax.set_title("training states (grey, darker: more) and the states each task visits (oracle replay)")
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, out)


def covered_share(data: np.ndarray, path: np.ndarray, bins: int = 30) -> float:
    """Fraction of ``path``'s (V, β) points in a cell of a ``bins``² grid that holds training states."""
    low, high = data.min(axis=0), data.max(axis=0)
    span = np.where(high > low, high - low, 1.0)
    cell = lambda p: np.floor((p - low) / span * bins).astype(int)  # noqa: E731
    occupied = {tuple(c) for c in cell(data)}
    inside = [(0 <= c).all() and (c <= bins).all() and tuple(c) in occupied for c in cell(path)]
    return float(np.mean(inside)) if inside else 0.0


def score_figure(scores: dict[str, dict], outcome: dict[str, float], label: str, out: Path) -> Path:
    """Each controller's drive (or closed-loop return) against two offline scores known before it:
    the one-step loss and the rule's 25-step open-loop error; laws that feed back on their actuators'
    own state drawn as crosses. Log axes: the scores span decades."""
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.6), sharey=True)
    names = [n for n in scores if n in outcome]
    plain = [n for n in names if n != "nominal" and scores[n].get("feedback", 0.0) == 0]
    named = {n for n in names if n not in plain or len(plain) <= 5}  # a cluster of dots stays unlabelled
    for ax, key, title in zip(
        axes,
        ("one_step_loss", "open_loop_25"),
        ("one-step LFBL loss", "25-step open-loop error"),
        strict=True,
    ):
        for name in names:
            feeds = scores[name].get("feedback", 0.0) > 0
            color = "tab:red" if name == "nominal" else ("tab:orange" if feeds else "tab:blue")
            front = {"zorder": 3, "s": 60} if name == "nominal" else {"zorder": 2, "s": 40}
            ax.scatter(scores[name][key], outcome[name], marker="x" if feeds else "o", color=color, **front)
            if name in named:
                ax.annotate(name, (scores[name][key], outcome[name]), fontsize=7, xytext=(4, 2),
                            textcoords="offset points")  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel(f"{title} (held-out logged steps; lower is better)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(label)
    axes[1].scatter([], [], marker="x", color="tab:orange", label="reads the actuators' own state")
    axes[1].scatter(
        [],
        [],
        marker="o",
        color="tab:blue",
        label=f"does not ({len(plain)}" + ("; names in the table)" if len(plain) > 5 else ")"),
    )
    axes[1].scatter([], [], marker="o", color="tab:red", label="nominal")
    axes[1].legend(loc="best", fontsize=8)
    fig.suptitle("Offline scores known before the drive, against the drive")
    return _save(fig, out)
