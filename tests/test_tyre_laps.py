"""The tyre car's laps: roads in metres with bends no tighter than asked, a speed profile within the
tyres' friction ellipse, a reference whose feed-forward is the profile's own acceleration, and the
closed loop through an exported law, which laps a gentle road and scores a law that steers the wrong
way as lost."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from analysis.tyre_laps import LapsConfig, OnnxLaw, drive_laps, within_grip
from analysis.tyre_laps_report import completed, headline, law_styles, markdown, nominal_limit, summarize
from collectors.racing.road import RoadConfig, lap_reference, road, speed_profile

GRIP = 8.0


def _engine(v):
    return np.full_like(np.asarray(v, dtype=float), 3.0)


@pytest.mark.parametrize("seed", range(6))
def test_a_road_is_closed_smooth_and_no_tighter_than_asked(seed):
    config = RoadConfig()
    r = road(seed, config)
    gaps = np.linalg.norm(np.diff(np.vstack([r.points, r.points[:1]]), axis=0), axis=1)
    assert gaps.max() < 1.5 * config.spacing  # closed: the last point is next to the first
    assert np.abs(r.curvature).max() <= 1 / config.min_radius + 1e-9
    # the curvature is the points' own: the turning of the tangent per metre
    turn = np.diff(np.unwrap(np.arctan2(r.tangent[:, 1], r.tangent[:, 0]))) / np.diff(r.arc)
    np.testing.assert_allclose(turn, 0.5 * (r.curvature[1:] + r.curvature[:-1]), atol=2e-3)
    total = np.sum(np.diff(np.unwrap(np.arctan2(r.tangent[:, 1], r.tangent[:, 0]))))
    assert abs(abs(total) - 2 * np.pi) < 0.05  # one turn round, left or right


def test_roads_turn_both_ways_and_differ_by_seed():
    turns = {np.sign(np.sum(road(s).curvature)) for s in range(8)}
    assert turns == {-1.0, 1.0}
    assert not np.allclose(road(1).points[:100], road(2).points[:100])


def test_the_profile_keeps_within_the_friction_ellipse():
    r = road(3)
    speed = speed_profile(r, GRIP, 30.0, _engine, longitudinal=0.5)
    lateral = speed**2 * np.abs(r.curvature)
    assert lateral.max() <= GRIP * (1 + 1e-6) and lateral.max() > 0.9 * GRIP  # it corners at the limit
    step = np.diff(np.concatenate([r.arc, [r.length]]))
    along = (np.roll(speed, -1) ** 2 - speed**2) / (2 * step)  # the speed's change, point to point
    room = 0.5 * GRIP * np.sqrt(np.maximum(0, 1 - (lateral / GRIP) ** 2))
    assert np.all(along <= np.minimum(room, 3.0) + 1e-6) and np.all(-along <= np.roll(room, -1) + 1e-6)


def test_the_reference_is_the_profile_in_time():
    r = road(4)
    speed = speed_profile(r, GRIP, 30.0, _engine)
    ref = lap_reference(r, speed, 0.02, extra=2.0)
    expected = np.sum(np.diff(np.concatenate([r.arc, [r.length]])) / speed)
    assert ref.lap_time == pytest.approx(expected, rel=2e-3)
    # the feed-forward is the reference's own acceleration (away from the lap's seam)
    velocity = ref.xi[:, [1, 3]]
    numeric = np.gradient(velocity, 0.02, axis=0)
    inner = slice(5, int(ref.lap_time / 0.02) - 5)
    assert np.median(np.linalg.norm(numeric[inner] - ref.a[inner], axis=1)) < 0.05 * GRIP
    assert ref.s[-1] >= r.length and np.all(np.diff(ref.s) > 0)


def test_v_is_held_to_the_friction_ellipse():
    rng = np.random.default_rng(0)
    v, heading = rng.normal(0, 15, (500, 2)), rng.uniform(-np.pi, np.pi, 500)
    held = within_grip(v, heading, 10.0, 0.5)
    c, s = np.cos(heading), np.sin(heading)
    along, across = c * held[:, 0] + s * held[:, 1], -s * held[:, 0] + c * held[:, 1]
    assert np.all(np.abs(across) <= 10 + 1e-9)
    assert np.all((along / 5.0) ** 2 + (across / 10.0) ** 2 <= 1 + 1e-9)
    small = np.array([[1.0, -0.5]])
    np.testing.assert_allclose(within_grip(small, np.array([0.3]), 10.0, 0.5), small)  # inside: untouched


def _row(law, grip, rms, finished=True, off=0.0, spun=False):
    return {
        "law": law, "road": 1, "grip": grip, "finished": finished, "spun": spun,
        "lost": not finished and not spun,
        "rms_lateral": rms, "max_lateral": 2 * rms, "rms_along": rms / 2, "max_along": rms,
        "lap_time": 20.0 if finished else None, "reference_lap_time": 20.0, "off_road_s": off,
    }  # fmt: skip


@pytest.mark.parametrize("laws", [3, 14, 40])
def test_every_law_in_the_figure_has_a_look_of_its_own(laws):
    styles = law_styles([f"law-{i}" for i in range(laws)])
    looks = {(s["color"], s["linestyle"], s["marker"]) for s in styles.values()}
    assert len(styles) == laws and len(looks) == laws


def test_the_summary_counts_a_lap_off_the_road_as_not_completed():
    config = LapsConfig(tracks=2, grips=(0.6, 0.8))
    rows = [
        _row("nominal", 0.6, 0.2), _row("nominal", 0.6, 0.3),
        _row("nominal", 0.8, 0.9), _row("nominal", 0.8, 1.5, off=0.4),
        _row("direct", 0.6, 0.1), _row("direct", 0.6, 0.1),
        _row("direct", 0.8, 0.3), _row("direct", 0.8, 0.4, finished=False, spun=True),
    ]  # fmt: skip
    assert not completed(rows[3])
    summary = summarize(rows, config)
    assert summary["nominal"][0.8]["completed"] == 1 and summary["direct"][0.8]["spins"] == 1
    # a lap not completed scores the abort distance, so it never looks better than one that went round
    assert summary["direct"][0.8]["lap_error"] == pytest.approx((0.3 + config.abort_distance) / 2)
    assert nominal_limit(summary, config.grips) == 0.8
    choice = {"chosen": "direct", "why": "the lowest open loop 25 (0.01)", "scores": {}}
    top = headline(summary, choice, config)
    assert top["rms_lateral_cut"] == pytest.approx(1 - 0.3 / 0.9) and top["chosen_completed_there"] == 1
    text = markdown(summary, choice, top, {"open_loop_25": 1.0}, config)
    assert "Chosen before any drive" in text and "| direct | 80 % | 1/2 | 1 | 0 |" in text


class _Mirrored:
    """A law that steers the other way: the closed loop must lose the car, not lap it."""

    def __init__(self, law: OnnxLaw) -> None:
        self.law, self.model, self.columns = law, law.model, law.columns

    def __call__(self, signals, v):
        return self.law(signals, v) * np.array([1.0, -1.0])


@pytest.mark.slow
@pytest.mark.xdist_group("tyre-law")  # shares the session's nominal_law with the gain scan's test
def test_the_nominal_law_laps_a_gentle_road_and_a_mirrored_one_is_lost(nominal_law, monkeypatch):
    import analysis.tyre_laps as laps

    small = RoadConfig(radius=20.0, swing=0.1, min_radius=15.0)
    monkeypatch.setattr(laps, "road", lambda seed: road(seed, small))
    config = dataclasses.replace(LapsConfig(), tracks=1, seed=7, grips=(0.4,))
    rows = drive_laps({"nominal": nominal_law, "mirrored": _Mirrored(nominal_law)}, config)
    nominal, mirrored = rows
    assert nominal["finished"] and not nominal["spun"] and nominal["off_road_s"] == 0.0
    assert nominal["rms_lateral"] < 0.3 and nominal["lap_time"] == pytest.approx(
        nominal["reference_lap_time"], abs=0.2
    )
    assert not mirrored["finished"] and (mirrored["lost"] or mirrored["spun"])


def test_a_car_the_model_overflowed_has_spun_and_not_finished():
    from analysis.tyre_laps import Cars, Roads, _score, start_state
    from collectors.plants.tyre_car import TyreCar

    config, car = LapsConfig(), TyreCar.of("std", 2)
    r = road(3)
    x = car.from_planar(np.stack([start_state(r, 15.0, car.params)] * 2))
    x[1, :2] = np.inf  # an inf position lies "past" the finish line
    cars = Cars(
        x=x, car=car, beta_cmd=np.zeros(2), delta_cmd=np.zeros(2), inputs=np.zeros((2, 2)),
        prev_u=np.zeros((2, 2)), index=np.zeros(2, dtype=int), base=np.zeros(2),
        running=np.ones(2, dtype=bool),
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and without numpy's warnings about the inf on the way
        _score(cars, Roads.of([r]), np.zeros(2, dtype=int), np.zeros(2), 0.02, config)
    assert list(cars.finished) == [False, False] and list(cars.spun) == [False, True]
    assert list(cars.running) == [True, False]


def test_a_law_that_is_not_one_is_refused_in_one_line(tmp_path):
    from analysis.tyre_laps_report import laws_of
    from lfbl_data.errors import LfblError

    (tmp_path / "laws").mkdir()
    with pytest.raises(LfblError, match="no laws in"):
        laws_of(tmp_path, None)
    with pytest.raises(LfblError, match="export it with lfbl-learn law"):
        laws_of(tmp_path, ["direct"])
    (tmp_path / "laws" / "direct.onnx").write_bytes(b"not a graph")
    with pytest.raises(LfblError, match="is not an ONNX graph"):
        laws_of(tmp_path, None)
