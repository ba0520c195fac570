"""What ``lfbl-learn`` prints when a learner finishes: its held-out and offline scores beside the
nominal's (and the oracle's, where the plant is simulated), and which policy or epoch it exported."""

from __future__ import annotations

import sys

import numpy as np


def print_comparison(d: dict) -> None:
    _print_scores(d)
    training = d.get("training", {})
    if training.get("exported") == "nominal":  # SAC that never beat the nominal on validation
        print(
            f"exported the nominal model (a zero correction): no SAC policy beat it on validation (the "
            f"best, step {training['selected_step']:,}, scored {training['best_validation_vs_nominal']:.3g}× "
            "the nominal's)"
        )
    elif "selected_step" in training:  # SAC: which policy was exported (--quiet prints nothing else)
        chosen = f"step {training['selected_step']:,} of {training['steps']:,}"
        print(f"exported the policy of {chosen} (best on validation)")
    if "selected_epoch" in training:
        polished = ", then polished by L-BFGS" if training["polished"] else ""
        chosen = f"epoch {training['selected_epoch']} of {training['epochs']}{polished}"
        left_out = "; its L-BFGS polish left out: it put the law at its gain bound"
        note = left_out if training.get("polish_onto_bound") else ""
        print(f"exported {chosen} (best on validation{note})")
    for warning in d.get("warnings", []):
        print(f"lfbl-learn: warning: {warning}", file=sys.stderr)


def _print_scores(d: dict) -> None:
    if "open_loop_error" in d:  # scored offline, on the held-out logged steps
        loss, error, steps = d["heldout_loss"], d["open_loop_error"], d["open_loop_steps"]
        print(f"offline, on {d['heldout_steps']:,} held-out steps       nominal      learned")
        ratio = loss["learned"] / loss["nominal"]
        change = f"{100 * (1 - ratio):.1f} % cut" if ratio <= 1 else f"{ratio:.3g}× the nominal's: worse"
        print(
            f"held-out one-step LFBL loss          {loss['nominal']:.3e}   {loss['learned']:.3e}   ({change})"
        )
        if np.isfinite(error["nominal"]):
            print(f"{steps}-step open-loop position error    {error['nominal']:.3e}   {error['learned']:.3e}")
        else:
            print(f"{steps}-step open-loop position error    n/a (no held-out episode has {steps} steps)")
        if "episode_loss" in d:
            n, m = d["episode_loss"]["nominal"], d["episode_loss"]["learned"]
            print(f"per episode: median loss               {n['median']:.3e}   {m['median']:.3e}")
            if len(d["heldout_episodes"]) > 1:
                print(f"             std over episodes         {n['std']:.3e}   {m['std']:.3e}")
            else:  # one episode has no spread to measure
                print("             std over episodes         n/a (one held-out episode)")
            trimmed = f"{n['step_trimmed_mean']:.3e}   {m['step_trimmed_mean']:.3e}"
            print(f"steps' 10 %-trimmed mean loss        {trimmed}")
            print(f"held-out episodes: {', '.join(map(str, d['heldout_episodes']))}")
        if "floor_loss" in d:
            print(
                f"no controller goes below {d['floor_loss']:.3e} on these steps (the part of each step no "
                "virtual input produces: the positions' and velocities' disagreement)"
            )
    if "evaluate_by" in d:  # a CarRacing learner: drive the stack with it
        print(
            f"this log's plant is not simulated here; evaluate the correction by driving: {d['evaluate_by']}"
        )
    if "open_loop_error" in d or "evaluate_by" in d:
        return
    episodes = d["heldout_episodes"]
    print(f"held-out: {d['heldout_steps']:,} steps of episode(s) {', '.join(map(str, episodes[:12]))}"
          + (f" and {len(episodes) - 12} more" if len(episodes) > 12 else ""))  # fmt: skip
    print("                  nominal      learned      oracle")
    loss = d["heldout_loss"]
    print(f"held-out loss   {loss['nominal']:.3e}   {loss['learned']:.3e}   {loss['oracle']:.3e}")
    ret = d["e1_return"]
    print(f"E1 return       {ret['nominal']:9.2f}    {ret['learned']:9.2f}    {ret['oracle']:9.2f}")
    for name, t in d.get("tasks", {}).items():
        r = {k: t[k]["return"] for k in ("nominal", "learned", "oracle")}
        print(f"{name + ' return':<15} {r['nominal']:9.2f}    {r['learned']:9.2f}    {r['oracle']:9.2f}")
    gap = d["gap_closed_heldout_loss"]
    heldout = f"{100 * gap:.2f} %" if gap is not None else d.get("heldout_gap_note", "n/a")
    print(
        f"gap closed: E1 return {100 * d['gap_closed_e1_return']:.2f} %, held-out loss {heldout}"
        + "".join(f", {n} return {100 * t['gap_closed_return']:.2f} %" for n, t in d.get("tasks", {}).items())
    )
