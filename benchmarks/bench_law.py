"""Latency of the exported law at batch 1: one call of the ONNX graph on onnxruntime (one thread)
against one call of the Python controller (numpy), same run, for the nominal law and a correction.

    python benchmarks/bench_law.py --log LOG [--controller CORRECTION ...] [--calls 5000]

A shared machine's speed drifts by 2× within minutes, so every callable is timed in turn, in 10 blocks
of ``calls / 10`` calls, and the best block's median is printed; beside it, the runtime's own floor
(a graph of one Identity node, the same inputs) and each graph's node count: at batch 1 a node costs
about the same whatever it computes.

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
import onnx
import onnxruntime

from collectors.control.corrections import learned_controller
from collectors.control.features import correction_state, has_lag_state, has_measured
from learners.evaluate import controller_of, model_of
from learners.law_export import Law, export_law, law_correction, write_law
from lfbl_data import read_log

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "bicycle_small.mcap"


PROVIDERS = ["CPUExecutionProvider"]


def python_call(controller, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    return controller(x, v).u_cmd


def onnx_call(session, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    return session.run(None, {"x": x, "v": v})[0]


BLOCKS = 10


def per_call_us(calls: dict, rows: list, count: int) -> dict[str, float]:
    """Each callable's time [µs] of one call: the best over BLOCKS of the median of ``count / BLOCKS``
    calls on the logged rows in turn, the callables timed block by block in turn."""
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(BLOCKS):
        for name, fn in calls.items():
            times = []
            for i in range(max(1, count // BLOCKS)):
                x, v = rows[i % len(rows)]
                began = time.perf_counter()
                fn(x, v)
                times.append(time.perf_counter() - began)
            best[name] = min(best[name], statistics.median(times) * 1e6)
    return best


def floor_session(columns: int, options) -> onnxruntime.InferenceSession:
    """A graph of one Identity node with the law's inputs: what any call costs the runtime."""
    from onnx import TensorProto, helper

    shapes = (("x", columns), ("v", 2))
    inputs = [helper.make_tensor_value_info(n, TensorProto.DOUBLE, ["rows", k]) for n, k in shapes]
    output = helper.make_tensor_value_info("u", TensorProto.DOUBLE, ["rows", 2])
    graph = helper.make_graph([helper.make_node("Identity", ["v"], ["u"])], "floor", inputs, [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    return onnxruntime.InferenceSession(model.SerializeToString(), options, providers=PROVIDERS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=FIXTURE)
    parser.add_argument("--controller", type=Path, nargs="*", default=[])
    parser.add_argument("--calls", type=int, default=5000)
    args = parser.parse_args()
    if missing := [str(p) for p in [args.log, *args.controller] if not p.exists()]:
        parser.error(f"no such log or correction: {', '.join(missing)}")
    log = read_log(args.log)
    x, v = correction_state(log.steps), log.steps.select("v.a_x", "v.a_y").to_numpy()
    rows = [(x[i : i + 1].copy(), v[i : i + 1].copy()) for i in range(0, len(x), max(1, len(x) // 500))]
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    floor_call = functools.partial(onnx_call, floor_session(x.shape[1], options))
    calls, nodes = {"runtime floor (one Identity node)": floor_call}, {}
    for correction in [None, *args.controller]:
        name = "nominal" if correction is None else str(correction)
        controller = learned_controller(
            model_of(log), controller_of(log), correction, plant=log.plant_kind,
            lag_state=has_lag_state(log.steps), measured=has_measured(log.steps),
        )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            written = write_law(correction, args.log, Path(tmp) / "law.onnx")
            graphs = {name: written["path"]}
            if written["graph"] == "direct":  # the generic law of the same program, which it replaces
                law = Law(
                    model_of(log), controller_of(log).speed_floor, law_correction(correction), x.shape[1]
                )
                graphs[f"{name} (generic graph)"] = str(
                    export_law(law, x.shape[1], Path(tmp) / "generic.onnx")
                )
            for label, path in graphs.items():
                calls[label] = functools.partial(
                    onnx_call, onnxruntime.InferenceSession(path, options, PROVIDERS)
                )
                calls[f"{label} (Python)"] = functools.partial(python_call, controller)
                nodes[label] = len(onnx.load(path).graph.node)
    times = per_call_us(calls, rows, args.calls)
    floor = times.pop("runtime floor (one Identity node)")
    print(
        f"one call at batch 1, best of {BLOCKS} medians of {args.calls // BLOCKS:,} ({args.log}); "
        f"runtime floor {floor:.1f} µs:"
    )
    for name, count in nodes.items():
        python, graph = times[f"{name} (Python)"], times[name]
        print(f"  {name:<32} Python controller {python:8.1f} µs (baseline)   ONNX law {graph:6.1f} µs"
              f" ({count} nodes, {(graph - floor) / count:.2f} µs a node above the floor)"
              f"  ({python / graph:.1f}× faster)")  # fmt: skip


if __name__ == "__main__":
    main()
