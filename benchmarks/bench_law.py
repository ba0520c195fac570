"""Latency of the exported law at batch 1: one call of the ONNX graph on onnxruntime (one thread)
against one call of the Python controller (numpy), same run, for the nominal law and a correction.

    python benchmarks/bench_law.py --log LOG [--controller CORRECTION ...] [--calls 5000]

Defaults: the fixture bicycle log and its nominal law (no learner needed); ``make tyres`` gives a
recorded-car log and its corrections (``--log runs/tyres/logs/drives --controller
runs/tyres/learn/direct``).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime

from collectors.control.corrections import learned_controller
from collectors.control.features import correction_state, has_lag_state, has_measured
from learners.evaluate import controller_of, model_of
from learners.law_export import write_law
from lfbl_data import read_log

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "bicycle_small.mcap"


PROVIDERS = ["CPUExecutionProvider"]


def python_call(controller, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    return controller(x, v).u_cmd


def onnx_call(session, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    return session.run(None, {"x": x, "v": v})[0]


def per_call_us(fn, rows: list, calls: int) -> float:
    """The median time [µs] of one call, over ``calls`` calls on the logged rows in turn."""
    times = []
    for i in range(calls):
        x, v = rows[i % len(rows)]
        began = time.perf_counter()
        fn(x, v)
        times.append(time.perf_counter() - began)
    return statistics.median(times) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=FIXTURE)
    parser.add_argument("--controller", type=Path, nargs="*", default=[])
    parser.add_argument("--calls", type=int, default=5000)
    args = parser.parse_args()
    log = read_log(args.log)
    x, v = correction_state(log.steps), log.steps.select("v.a_x", "v.a_y").to_numpy()
    rows = [(x[i : i + 1].copy(), v[i : i + 1].copy()) for i in range(0, len(x), max(1, len(x) // 500))]
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    print(f"one call at batch 1, median of {args.calls:,} ({args.log}):")
    for correction in [None, *args.controller]:
        with tempfile.TemporaryDirectory() as tmp:
            write_law(correction, args.log, Path(tmp) / "law.onnx")
            session = onnxruntime.InferenceSession(str(Path(tmp) / "law.onnx"), options, PROVIDERS)
        controller = learned_controller(
            model_of(log), controller_of(log), correction, plant=log.plant_kind,
            lag_state=has_lag_state(log.steps), measured=has_measured(log.steps),
        )  # fmt: skip
        python = per_call_us(functools.partial(python_call, controller), rows, args.calls)
        graph = per_call_us(functools.partial(onnx_call, session), rows, args.calls)
        name = "nominal" if correction is None else str(correction)
        print(f"  {name:<32} Python controller {python:8.1f} µs (baseline)   ONNX law {graph:6.1f} µs"
              f"  ({python / graph:.1f}× faster)")  # fmt: skip


if __name__ == "__main__":
    main()
