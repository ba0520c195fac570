"""The gain scan: a law with one input's gain on v scaled, exactly and nothing else; its tables, its
refusals in one line, and (slow) the command end to end on a small road."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from numpy.testing import assert_allclose

from analysis.tyre_gain_scan import INPUTS, ScaledGain, by_factor, main, markdown, scanned_laws
from analysis.tyre_laps import LapsConfig
from analysis.tyre_laps_report import summarize


class _Affine:
    """u = β(x) + α(x) v with β and α depending on the signals, as an exported law."""

    model, columns = {"l_r": 1.0}, ["speed"]

    def __call__(self, signals, v):
        s = signals["speed"][:, None]
        beta = np.hstack([0.1 * s, -0.2 * s])
        alpha = np.empty((len(s), 2, 2))
        alpha[:, 0, 0], alpha[:, 0, 1], alpha[:, 1, 0], alpha[:, 1, 1] = (
            s[:, 0],
            0.3,
            0.5 * s[:, 0],
            2 + s[:, 0],
        )
        return beta + np.einsum("nij,nj->ni", alpha, v)


def test_a_scaled_law_scales_one_row_of_its_gain_and_keeps_its_drift():
    law, rng = _Affine(), np.random.default_rng(0)
    signals, v = {"speed": rng.uniform(1, 20, 50)}, rng.normal(size=(50, 2))
    zero = np.zeros_like(v)
    for index in (0, 1):
        scaled = ScaledGain(law, index, 2.5)
        assert_allclose(scaled(signals, zero), law(signals, zero), atol=1e-12)  # β as it was
        delta, base = scaled(signals, v) - scaled(signals, zero), law(signals, v) - law(signals, zero)
        assert_allclose(delta[:, index], 2.5 * base[:, index], rtol=1e-12)
        assert_allclose(delta[:, 1 - index], base[:, 1 - index], rtol=1e-12)
    assert_allclose(ScaledGain(law, 1, 1.0)(signals, v), law(signals, v), atol=1e-12)


def test_the_scan_drives_the_law_once_and_each_other_factor_per_input():
    laws = scanned_laws(_Affine(), (0.5, 1.0, 2.0))
    assert list(laws) == ["×1", "acceleration ×0.5", "acceleration ×2", "slip rate ×0.5", "slip rate ×2"]
    config = LapsConfig(tracks=2, grips=(0.8,))
    row = {"finished": True, "off_road_s": 0.0, "spun": False, "lost": False, "lap_time": 30.0,
           "reference_lap_time": 30.0, "rms_lateral": 0.3, "max_lateral": 0.6, "rms_along": 0.1,
           "max_along": 0.2, "grip": 0.8}  # fmt: skip
    rows = [dict(row, law=name) for name in laws for _ in range(2)]
    rows[-1] |= {"finished": False, "lost": True}  # one lap of slip rate ×2 lost
    scan = by_factor(summarize(rows, config))
    assert list(scan) == list(INPUTS) and list(scan["slip rate"]) == [0.5, 1.0, 2.0]
    assert scan["slip rate"][1.0] is scan["acceleration"][1.0]  # the law itself, driven once
    assert scan["slip rate"][2.0][0.8]["completed"] == 1
    text = markdown(scan, "nominal", config, summarize(rows, config))
    assert (
        "| slip rate | 2 | 1/2 (0.300) | 1/2 |" in text and "| acceleration | 1 | 2/2 (0.300) | 2/2 |" in text
    )


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--factors", "0,1"], "--factors must lie in [0.05, 20]"),
        (["--factors", "x"], "--factors 'x': give numbers separated by commas"),
        (["--law", "direct"], "export it with lfbl-learn law"),
        (["--grips", "2"], "--grips must lie in (0, 1.2]"),
    ],
)
def test_the_scan_refuses_bad_input_in_one_line(tmp_path, capsys, argv, expected):
    (tmp_path / "laws").mkdir()
    assert main([str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert expected in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "gain-scan").exists()


@pytest.mark.slow
@pytest.mark.xdist_group("tyre-law")  # shares the session's nominal_law with the laps' test
def test_the_scan_writes_its_tables_and_figure(nominal_law, tmp_path, monkeypatch, capsys):
    import json

    import analysis.tyre_laps as laps
    from collectors.racing.road import RoadConfig, road

    small = RoadConfig(radius=20.0, swing=0.1, min_radius=15.0)
    monkeypatch.setattr(laps, "road", lambda seed: road(seed, small))
    (tmp_path / "laws").mkdir()
    shutil.copy(nominal_law.path, tmp_path / "laws" / "nominal.onnx")
    assert main([str(tmp_path), "--factors", "4", "--tracks", "1", "--seed", "7", "--grips", "0.4"]) == 0
    out = tmp_path / "gain-scan"
    result = json.loads((out / "scan.json").read_text())
    itself = result["scan"]["slip rate"]["1"]["0.4"]
    assert itself["completed"] == 1 and itself["rms_lateral"] < 0.3  # the law laps this gentle road
    assert result["scan"]["slip rate"]["4"]["0.4"]["tracks"] == 1
    assert (out / "gain_scan.png").stat().st_size > 10_000 and (out / "scan.csv").is_file()
    assert "| slip rate | 4 |" in capsys.readouterr().out
