"""The E3 stack on CarRacing (collectors/racing/stack.py): the steering map, the reference, a short
fixed-seed drive that must stay on the road, and the stack's log against the format's schemas."""

from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import polars as pl
import pytest
from numpy.testing import assert_allclose

from analysis.carracing_markdown import versus_nominal
from analysis.carracing_report import (
    PHASES,
    centre_distance,
    controller_metrics,
    episode_scores,
    gap_by_phase,
    limit_laps,
    limit_segments,
    stack_loss,
    stack_settings,
    track_references,
    with_limit,
    with_phases,
)
from analysis.report import build_report
from collectors.collection.carracing import CarRacingCollectConfig, StackDriver, run_episode
from collectors.control.controller import LinearizingController
from collectors.control.corrections import CorrectionFileError, PolicyResidual
from collectors.control.features import correction_state, features
from collectors.plants.bicycle import steering_angle
from collectors.plants.carracing import (
    CARRACING_MODEL,
    GEOMETRY,
    LAG_STATE,
    StateCarRacing,
    car_state,
    track_centerline,
)
from collectors.racing.pedals import load_pedal_map
from collectors.racing.reference import (
    TrackReference,
    curvature,
    friction_circle_lap_time,
    limit_lap_time,
    speed_profile,
)
from collectors.racing.stack import BETA_MAX, CarRacingStack, slip_of_steering, steer_command
from collectors.racing.stack_config import StackConfig
from learners.preprocess import training_samples
from lfbl_data import lfbl_loss, read_log
from lfbl_data.holds import hold_samples
from lfbl_data.writer import LogWriter
from tests.helpers import FIXTURES, check_against_schemas, run_cli

pytestmark = pytest.mark.slow  # make test-fast skips this module

PEDAL_NET = FIXTURES / "pedal_net.pt2"


def test_steering_map_round_trips_beta_and_front_wheel_angle():
    beta = np.linspace(-BETA_MAX, BETA_MAX, 101)
    delta = steering_angle(beta, CARRACING_MODEL)
    assert_allclose(slip_of_steering(delta, CARRACING_MODEL), beta, atol=1e-12)
    delta = np.linspace(-GEOMETRY.steer_max, GEOMETRY.steer_max, 101)
    assert_allclose(
        steering_angle(slip_of_steering(delta, CARRACING_MODEL), CARRACING_MODEL), delta, atol=1e-12
    )
    # Closed form at one point: tan δ = (l_f + l_r)/l_r · tan β.
    assert np.tan(steering_angle(np.array(0.1), CARRACING_MODEL)) == pytest.approx(
        3.24 / 1.5575 * np.tan(0.1), rel=1e-3
    )
    # The largest slip is full lock (the wheels' target −steer = 0.4 rad); a positive slip (left turn)
    # is CarRacing's negative steer.
    lock = GEOMETRY.steer_max
    assert steer_command(BETA_MAX) == pytest.approx(-lock) and steer_command(-BETA_MAX) == pytest.approx(lock)
    assert steer_command(0.0) == 0.0 and steer_command(2 * BETA_MAX) == -lock


def test_curvature_of_a_circle_and_a_profile_within_its_limits():
    angle = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    circle = 30.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    assert_allclose(curvature(circle, 3), 1 / 30.0, rtol=1e-3)  # counter-clockwise: positive
    config = StackConfig(top_speed=50.0, lateral_limit=((0.0, 20.0),), line="centre")
    reference = TrackReference(circle, config)
    assert_allclose(reference.speed, np.sqrt(20.0 * 30.0), rtol=1e-3)  # V²κ = lateral limit, under the cap
    ahead = reference.states(0.0, 0.0, 40, 0.02, config)
    speeds = np.hypot(ahead[:, 1], ahead[:, 3])
    assert speeds[0] == 0 and np.all(np.diff(speeds) <= config.accel_at(speeds[:-1]) * 0.02 + 1e-9)


def test_a_lateral_limit_that_rises_with_speed_gives_the_fixed_point_on_a_circle():
    """Grip 100 + 2V on a circle of radius R: V²/R = 100 + 2V, so V = R + √(R² + 100 R)."""
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    radius = 20.0
    circle = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    config = StackConfig(top_speed=1000.0, lateral_limit=((0.0, 100.0), (500.0, 1100.0)), line="centre")
    exact = radius + np.sqrt(radius**2 + 100.0 * radius)
    assert_allclose(TrackReference(circle, config).speed, exact, rtol=2e-3)


def test_a_profile_speeds_up_and_brakes_within_limits_that_depend_on_speed():
    """On a stadium, each step's speed-up stays within accel_at of the speed it starts from and each
    slow-down within brake_at of the speed it ends at, and both limits are reached somewhere."""
    from tests.test_racing_line import stadium

    points = stadium(radius=15.0, straight=400.0, spacing=2.0)
    config = StackConfig(
        top_speed=200.0,
        accel_limit=((0.0, 40.0), (60.0, 40.0), (90.0, 10.0)),
        brake_limit=((20.0, 30.0), (80.0, 90.0)),
        lateral_limit=((0.0, 150.0),),
        line="centre",
    )
    speed = speed_profile(points, config)
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    ahead = np.roll(speed, -1)
    gain = ahead**2 - speed**2
    assert np.all(gain <= 2 * config.accel_at(speed) * step + 1e-6)
    assert np.all(-gain <= 2 * config.brake_at(ahead) * step + 1e-6)
    assert np.isclose(gain, 2 * config.accel_at(speed) * step, rtol=1e-6).any()
    assert np.isclose(-gain, 2 * config.brake_at(ahead) * step, rtol=1e-6).any()
    assert speed.max() > 90.0  # past the last accel knot: the flat 10 beyond it still speeds up


def circle_track(radius: float, lateral: float, accel: float, points: int) -> tuple[np.ndarray, StackConfig]:
    """A circle's points and a stack config with constant grip and speed-up and no top speed to speak
    of, driven on the line itself."""
    angle = np.linspace(0, 2 * np.pi, points, endpoint=False)
    circle = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    limits = {"lateral_limit": ((0.0, lateral),), "accel_limit": ((0.0, accel),)}
    return circle, StackConfig(top_speed=1e3, line="centre", **limits)


def test_the_limit_lap_is_the_standing_start_lap_of_a_circle_in_closed_form():
    """Grip a_lat on a circle of radius R: top speed v = √(a_lat R), reached after v²/(2a) at a
    constant a; the lap is v/a + (2πR − v²/(2a))/v."""
    radius, lateral, accel = 30.0, 120.0, 40.0
    circle, config = circle_track(radius, lateral, accel, 2000)
    v = np.sqrt(lateral * radius)
    exact = v / accel + (2 * np.pi * radius - v * v / (2 * accel)) / v
    assert limit_lap_time(TrackReference(circle, config), config) == pytest.approx(exact, rel=1e-5)


def test_a_drive_at_constant_speed_round_a_circle_loses_its_closed_form_time_in_each_phase():
    """The limit lap of a circle speeds up at a to v = √(a_lat R) over s₁ = v²/(2a) in v/a, then corners
    at v. A car at w = 0.4 v from the start loses s₁/w − v/a speeding up and (2πR − s₁)(1/w − 1/v)
    cornering, and nothing braking; it is sampled every dt and stops 3 % short of the line's end. (The
    speed-up's last stretch within 0.05 % of v counts as cornering: 0.3 % of its loss moves.)"""
    radius, lateral, accel, dt = 30.0, 120.0, 40.0, 0.02
    circle, config = circle_track(radius, lateral, accel, 2000)
    v, lap = np.sqrt(lateral * radius), 2 * np.pi * radius
    w, s1 = 0.4 * v, v * v / (2 * accel)
    driven = 0.97 * lap
    angle = w * np.arange(0.0, driven / w, dt) / radius
    positions = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    reference = TrackReference(circle, config)
    lost = gap_by_phase(positions, dt, reference, limit_segments({0: reference}, config)[0])
    assert list(lost) == list(PHASES)
    assert lost["speeding_up"] == pytest.approx(s1 / w - v / accel, rel=5e-3)
    assert lost["cornering"] == pytest.approx((driven - s1) * (1 / w - 1 / v), rel=5e-3)
    assert lost["braking"] == 0.0


def test_the_friction_circle_lap_of_a_circle_is_its_closed_form():
    """On a circle of radius R at a constant lateral grip L the cornering speed is V* = √(LR), and from
    rest the car speeds up at a = A·√(1 − (V²/V*²)²): it reaches V* after s* = πV*²/(4A) (∫v dv/a
    with w = V²/V*²) in t* = (V*/A)·∫₀¹ du/√(1 − u⁴), then laps the rest at V*."""
    from scipy.integrate import quad

    radius, lateral, accel = 50.0, 200.0, 44.0
    circle, config = circle_track(radius, lateral, accel, 4000)
    top = np.sqrt(lateral * radius)
    reach = np.pi * top**2 / (4 * accel)
    exact = top / accel * quad(lambda u: 1 / np.sqrt(1 - u**4), 0, 1)[0] + (2 * np.pi * radius - reach) / top
    reference = TrackReference(circle, config)
    assert friction_circle_lap_time(reference, config) == pytest.approx(exact, rel=2e-3)
    assert friction_circle_lap_time(reference, config) > limit_lap_time(reference, config)
    on_circle = dataclasses.replace(config, friction_circle=True)
    assert limit_lap_time(TrackReference(circle, on_circle), on_circle) == friction_circle_lap_time(
        reference, config
    )


def test_on_the_friction_circle_a_profile_is_never_faster_and_brakes_earlier_into_a_bend():
    """The stadium's profile on the friction circle lies at or below the plain one everywhere, equal on
    the bends' cornering limit and on the straights' top speed, and below it where a bend is braked into."""
    from tests.test_racing_line import stadium

    points = stadium(radius=15.0, straight=400.0, spacing=2.0)
    plain = StackConfig(top_speed=80.0, line="centre")
    circle = dataclasses.replace(plain, friction_circle=True)
    fast, slow = speed_profile(points, plain), speed_profile(points, circle)
    assert np.all(slow <= fast + 1e-9)
    assert np.isclose(slow.min(), fast.min()) and np.isclose(slow.max(), fast.max())
    assert (fast - slow).max() > 5.0


def test_the_report_gives_each_tracks_lap_against_the_limit_the_stack_planned_with(tmp_path):
    """A stack lap of tuning track 3: the report's limit lap is limit_lap_time on the stack's own line
    and settings, and the car, starting at rest like the limit, does not beat it; the friction circle's
    lap on the same line is slower than the limit's, both gaps are in the per-track table, and the
    nominal's gap to the circle is given as the most a correction could gain in points."""
    out = tmp_path / "run" / "eval" / "nominal.mcap"
    result = run_cli(
        "collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(PEDAL_NET),
        "--track-seeds", "3", "--out", str(out), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    log = read_log(out)
    settings = stack_settings({"nominal": log})
    centre = log.tracks["centerline"][0].struct.unnest().select("x", "y").to_numpy()
    limit = limit_lap_time(TrackReference(centre, settings), settings)
    limits = limit_laps(track_references({"nominal": log}), settings)
    row = with_limit(episode_scores(log, stack_loss(log)), limits).row(0, named=True)
    assert row["limit_lap"] == pytest.approx(limit) and row["lap_completed"]
    assert row["gap_to_limit"] == pytest.approx(row["lap_time"] - limit)
    assert 0 < row["gap_to_limit"] < 0.3 * limit
    report = run_cli("analysis.cli", str(tmp_path / "run"))
    assert report.returncode == 0, report.stderr
    text = (tmp_path / "run" / "report" / "report.md").read_text()
    circle = friction_circle_lap_time(TrackReference(centre, settings), settings)
    assert row["circle_lap"] == pytest.approx(circle) and circle > limit
    assert row["gap_to_circle"] == pytest.approx(row["lap_time"] - circle)
    gaps = f"| {limit:.2f} | {row['gap_to_limit']:+.2f} | {circle:.2f} | {row['gap_to_circle']:+.2f} |"
    assert gaps in text
    # The most a correction can buy on this line: the nominal's gap to the circle, 5 points a second.
    ceiling = f"{row['gap_to_circle']:.2f} s from the friction circle here"
    assert ceiling in text and f"about {5 * row['gap_to_circle']:+.1f} points" in text
    # Split by phase, the gap is the car's time over the segments it drove minus the limit lap's: a
    # little more than the gap, which credits the car with the limit's time past the last tile.
    references = track_references({"nominal": log})
    segments = limit_segments(references, settings)
    lost = with_phases(with_limit(episode_scores(log, stack_loss(log)), limits), log, references, segments)
    lost = lost.row(0, named=True)
    total = sum(lost[f"lost_{name}"] for name in PHASES)
    assert row["gap_to_limit"] < total < row["gap_to_limit"] + 0.3
    assert lost["lost_speeding_up"] > 0
    split = " | ".join(f"{lost[f'lost_{name}']:+.2f}" for name in PHASES)
    assert f"| nominal | {split} |" in text


@pytest.mark.parametrize(
    "knots", [(), ((50.0, 10.0), (40.0, 20.0)), ((0.0, -5.0),), ((0.0, 1.0, 2.0),)], ids=str
)
def test_a_limit_that_is_not_rising_speed_and_positive_pairs_is_refused_in_one_line(knots):
    from lfbl_data.config import ConfigError

    with pytest.raises(ConfigError, match=r"stack\.brake_limit needs \[speed, limit\] pairs"):
        StackConfig(brake_limit=knots)


@pytest.fixture(scope="module")
def pedal_net():
    assert PEDAL_NET.is_file(), "run python tests/fixtures/make_fixtures.py to make the pedal net fixture"
    return load_pedal_map(PEDAL_NET)


def test_stack_drives_a_fixed_seed_stretch_without_leaving_the_road(pedal_net):
    env = StateCarRacing()
    env.reset(seed=3)
    centre = track_centerline(env)
    stack = CarRacingStack(StackConfig(), pedal_net)
    stack.reset(centre)
    worst = 0.0
    for _ in range(400):  # 8 s: the start, a straight at speed and the first bends
        x, ydot, extra = car_state(env)
        assert extra[-1] > 0, f"all four wheels off the road at {x[:2]}"
        worst = max(worst, float(np.min(np.linalg.norm(centre - x[:2], axis=1))))
        env.step(stack(x, ydot).command.astype(np.float32))
    assert worst < GEOMETRY.track_half_width  # the centre of mass never left the road
    assert env.tile_visited_count > 60 and car_state(env)[0][3] > 20  # and it got somewhere, at speed


def test_a_spinning_car_is_recovered_and_then_planned_for_again(pedal_net):
    angle = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    circle = 60.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # driven counter-clockwise
    stack = CarRacingStack(StackConfig(), pedal_net)
    stack.reset(circle)
    heading = 0.5 * np.pi  # along the track at (60, 0)
    spinning = np.array([60.0, 0.0, heading, 40.0, 0.9])  # the nose 0.9 rad off the velocity
    velocity = 40.0 * np.array([np.cos(heading + 0.9), np.sin(heading + 0.9)])
    step = stack(spinning, velocity)
    assert step.recovering and stack.recoveries == 1
    assert step.command[2] > 0.5 and step.command[0] == 0.0  # brake, wheels straight
    assert_allclose(step.u, 0.0) and step.xi_ref[0] == 60.0  # logged: no input, the reference at the car
    aligned = np.array([60.0, 0.0, heading + 0.05, 10.0, 0.0])
    step = stack(aligned, 10.0 * np.array([np.cos(heading), np.sin(heading)]))
    assert not step.recovering and stack.recoveries == 1 and stack.plan_xi is not None  # planned anew
    facing_away = np.array([60.0, 0.0, heading + np.pi, 5.0, 0.0])  # slow, but turned round
    assert stack(facing_away, -5.0 * np.array([np.cos(heading), np.sin(heading)])).recovering
    off = CarRacingStack(StackConfig(spin_slip=0.0), pedal_net)
    off.reset(circle)
    assert not off(spinning, velocity).recovering  # spin_slip = 0: never


def _check_against_schemas(path) -> int:
    """Every message's channel carries the format's schema for its topic, and its payload decodes."""
    return sum(map(len, check_against_schemas(path).values()))


def test_a_stack_log_passes_the_schema_checks_of_the_bicycle_logs(tmp_path, fixture_log):
    assert _check_against_schemas(fixture_log) > 600  # a bicycle log: every step and episode end
    out = tmp_path / "stack.mcap"
    result = run_cli(
        "collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(PEDAL_NET),
        "--track-seeds", "3", "--out", str(out), "--quiet", "--set", "steps=150",
        "--set", "exploration=5.0", "--set", "input_noise=[5.0,0.2]",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert _check_against_schemas(out) > 150
    log = read_log(out)
    assert log.steps.height == 150 and log.episodes["seed"].to_list() == [3]
    for group in ("xi_ref.p_x", "v_ref.a_x", "u.accel", "v.a_x", "command.steer"):
        assert log.steps[group].is_null().sum() == 0 and log.steps[group].abs().max() > 0, group
    assert json.loads(log.metadata["lfbl.run"]["model"])["l_r"] == pytest.approx(GEOMETRY.l_r)
    loss = lfbl_loss(log.steps, log.episodes, log.dt)
    scores = episode_scores(log, loss)
    assert scores["score"][0] == pytest.approx(log.steps["reward"].sum())
    assert scores["lap_completed"].to_list() == [False] and scores["tiles_visited"][0] > 10

    # lfbl-report on a run folder with the log as an evaluation drive: numbers from the log, figures.
    (tmp_path / "run" / "eval").mkdir(parents=True)
    (tmp_path / "run" / "eval" / "nominal.mcap").write_bytes(out.read_bytes())
    report = build_report(tmp_path / "run")
    metrics = json.loads((report.parent / "metrics.json").read_text())["carracing"]["nominal"]
    assert metrics["mean_score"] == pytest.approx(log.steps["reward"].sum())
    assert metrics["mean_step_loss"] == pytest.approx(np.nanmean(loss))
    for figure in ("carracing_tracks.png", "carracing_loss.png", "carracing_speed.png"):
        assert (report.parent / figure).stat().st_size > 10_000
    assert stack_settings({"nominal": log}) == StackConfig()  # the limit drawn is the one driven with
    other = SimpleNamespace(run=dataclasses.replace(log.run, config="retired_setting = 1\n"))
    assert stack_settings({"nominal": other}) is None  # another version's settings: no limit drawn
    assert "| nominal | 3 |" in report.read_text()


def test_a_missing_pedal_net_is_named_with_the_fix(tmp_path):
    result = run_cli(
        "collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(tmp_path / "none.pt"),
        "--track-seeds", "3", "--out", str(tmp_path / "x.mcap"),
    )  # fmt: skip
    assert result.returncode == 2 and "lfbl-learn preprocess" in result.stderr
    assert result.stderr.count("\n") == 1  # one line, no traceback


def test_carracing_learners_fit_from_stack_logs_and_say_how_to_evaluate(tmp_path):
    log = tmp_path / "logs"
    result = run_cli(
        "collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(PEDAL_NET),
        "--track-seeds", "3,4", "--out", str(log), "--workers", "2", "--quiet", "--set", "steps=200",
        "--set", "exploration=5.0", "--set", "input_noise=[10.0,0.3]",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    fit = run_cli("learners.cli", "lstsq", "--log", str(log), "--out", str(tmp_path / "lstsq"))
    assert fit.returncode == 0, fit.stderr
    assert "evaluate the correction by driving" in fit.stdout
    correction = json.loads((tmp_path / "lstsq" / "correction.json").read_text())
    assert np.isfinite(np.asarray(correction["offset"], dtype=float)).all()
    drive = run_cli(
        "collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(PEDAL_NET),
        "--controller", str(tmp_path / "lstsq"), "--track-seeds", "3", "--out", str(tmp_path / "d.mcap"),
        "--quiet", "--set", "steps=50",
    )  # fmt: skip
    assert drive.returncode == 0, drive.stderr
    assert read_log(tmp_path / "d.mcap").steps.select(pl.col("u.accel").is_finite().all()).item()


def test_the_lag_state_a_log_gives_is_the_one_the_stack_saw_and_lag_features_learn(tmp_path, pedal_net):
    # What the stack saw: a residual correction whose policy records its features (and adds nothing).
    seen = []

    def policy(phi):
        seen.append(phi.copy())
        return np.zeros((len(phi), 2), dtype=np.float32)

    names = ("V", "prev_gas", "prev_brake", "wheel_angle_lag", "rear_wheel_slip")
    controller = LinearizingController(
        CARRACING_MODEL, StackConfig().controller, residual=PolicyResidual(names, policy, np.ones(2))
    )
    config = CarRacingCollectConfig(policy="stack", preprocess=str(PEDAL_NET), track_seeds=(3,), steps=120)
    driver = StackDriver(config)
    driver.stack = CarRacingStack(config.stack, pedal_net, controller)
    batch = run_episode(StateCarRacing(), 3, driver, config.steps)
    out = tmp_path / "lag.mcap"
    with LogWriter(out) as writer:
        writer.write(batch)
    log = read_log(out)
    state = correction_state(log.steps)
    assert state.shape == (120, 5 + len(LAG_STATE))
    gas = log.steps["command.gas"].to_numpy()
    assert state[0, 5] == 0.0
    assert_allclose(state[1:, 5], gas[:-1])  # the previous step's gas
    # The features the policy saw at run time are the ones a learner computes from the log.
    assert_allclose(
        np.concatenate(seen), features(names, state, log.steps.select("v.a_x", "v.a_y").to_numpy())
    )
    assert np.abs(features(("wheel_angle_lag",), state)).max() > 0.01  # the joint does lag the command
    # A bicycle log has no lag state: a lag feature is refused, naming what gives one.
    with pytest.raises(CorrectionFileError, match="only the CarRacing stack"):
        features(("prev_gas",), np.zeros((3, 5)))


def test_the_pursuit_baseline_laps_a_track_and_the_report_counts_off_track_three_ways(tmp_path):
    """The bar the stack must clear: pursuit laps track seed 3 (a tuning track) without leaving the
    road; the report's numbers are computed from the log (centre distance checked by hand)."""
    out = tmp_path / "run" / "eval" / "pursuit.mcap"
    result = run_cli(
        "collectors.cli",
        "carracing",
        "--policy",
        "pursuit",
        "--track-seeds",
        "3",
        "--out",
        str(out),
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    log = read_log(out)
    assert log.run.policy == "pursuit"
    assert np.isnan(stack_loss(log)).all()  # pursuit does not linearize: no LFBL loss to report
    table = episode_scores(log, stack_loss(log))
    row = table.row(0, named=True)
    assert (
        row["lap_completed"]
        and row["score"] > 900
        and row["score"] == pytest.approx(log.steps["reward"].sum())
    )
    assert row["off_track"] == row["wheel_off"] == row["centre_off"] == row["stuck"] == 0
    assert row["mean_step_loss"] is None  # pursuit does not linearize: no LFBL loss to report
    distance = centre_distance(log)
    centre = log.tracks["centerline"][0].struct.unnest().select("x", "y").to_numpy()
    car = log.steps.select("x.p_x", "x.p_y").to_numpy()[::97]
    by_hand = [
        min(np.linalg.norm(p - (a + np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1) * (b - a)))
            for a, b in zip(centre, np.roll(centre, -1, axis=0), strict=True))
        for p in car
    ]  # fmt: skip
    np.testing.assert_allclose(distance[::97], by_hand, rtol=1e-9)
    metrics = controller_metrics(table)
    assert metrics["laps_completed"] == 1 and metrics["min_score"] == pytest.approx(row["score"])
    report = run_cli("analysis.cli", str(tmp_path / "run"))  # a driver without LFBL loss prints "—"
    assert report.returncode == 0, report.stderr
    assert "CarRacing pursuit" in report.stdout and "mean LFBL loss per step —" in report.stdout


def test_pedal_holds_are_held_random_pedals_the_pedal_net_fits_on_and_the_lfbl_learners_refuse(tmp_path):
    """``pedal_holds``: a random held pedal on a share of holds while the stack steers, so the pedal
    net sees the speeds the stack drives at; such a log is for ``lfbl-learn preprocess`` only."""
    stack = ["collectors.cli", "carracing", "--policy", "stack", "--preprocess", str(PEDAL_NET), "--quiet"]
    pedal_log, plain_log, holds_log = (tmp_path / f"{name}.mcap" for name in ("pedal", "plain", "holds"))
    settings = ["--track-seeds", "3", "--set", "steps=300"]
    held_pedals = ["--set", "pedal_holds=0.5", "--set", "pedal_max=0.8", "--set", "brake_max=0.6"]
    for out, extra in ((pedal_log, held_pedals), (plain_log, [])):
        result = run_cli(*stack, *settings, "--out", str(out), *extra)
        assert result.returncode == 0, result.stderr
    # the held pedals' range without pedal_holds is read by nothing: refused, not dropped
    unread = run_cli(*stack, *settings, "--out", str(tmp_path / "unread.mcap"), "--set", "pedal_max=0.8")
    assert unread.returncode == 2 and "does not read pedal_max" in unread.stderr
    pedal, plain = read_log(pedal_log), read_log(plain_log)
    held = training_samples(pedal)
    holds = len(hold_samples(pedal.steps, pedal.episodes, 10, pedal.dt))
    assert 0.3 * holds < held.height < 0.7 * holds  # about half the holds, the rest the net's pedal
    pedal_value = held["command.gas"] - held["command.brake"]
    assert pedal_value.min() >= -0.6 and pedal_value.max() <= 0.8 and pedal_value.n_unique() == held.height
    assert held["speed"].max() > 40  # at the stack's speeds, not only from rest
    assert training_samples(plain).height < 0.1 * holds  # the net's own pedal varies within a hold

    refused = run_cli("learners.cli", "direct", "--log", str(pedal_log), "--out", str(tmp_path / "d"))
    assert refused.returncode == 2 and "pedal_holds = 0.5" in refused.stderr
    assert "lfbl-learn preprocess" in refused.stderr
    assert refused.stderr.count("\n") == 1

    result = run_cli("collectors.cli", "carracing", "--episodes", "2", "--set", "steps=300", "--out",
                     str(holds_log), "--quiet")  # fmt: skip
    assert result.returncode == 0, result.stderr
    fit = run_cli("learners.cli", "preprocess", "--log", str(holds_log), str(pedal_log), "--out",
                  str(tmp_path / "pre"), "--set", "epochs=5")  # fmt: skip
    assert fit.returncode == 0, fit.stderr
    both = training_samples(read_log(holds_log)).height + held.height
    assert f"on {both:,} holds" in fit.stdout
    assert str(pedal_log) in (tmp_path / "pre" / "config.toml").read_text()
    # the same log twice would put copies of training holds in the held-out set: refused, one line
    twice = run_cli("learners.cli", "preprocess", "--log", str(holds_log), str(holds_log), "--out",
                    str(tmp_path / "twice"))  # fmt: skip
    assert twice.returncode == 2 and "is given twice in --log" in twice.stderr
    assert twice.stderr.count("\n") == 1 and not (tmp_path / "twice").exists()
    assert json.loads((tmp_path / "pre" / "evaluation.json").read_text())["warnings"] == []


def test_a_pedal_net_no_better_than_a_constant_says_so(tmp_path):
    """learning_rate = 1 wrote a pedal net 5× worse than a constant, silently (issue #40, item 4)."""
    from learners.preprocess import write_results

    tracking = pl.DataFrame({"desired": [1.0, 2.0], "achieved": [1.0, 2.5]})
    stats = {"heldout_mse": 0.5, "constant_mse": 0.1, "heldout_rmse": 0.5**0.5}
    (warning,) = write_results(tmp_path, stats, tracking)["warnings"]
    assert "no better than a constant" in warning and "lower learning_rate" in warning
    assert json.loads((tmp_path / "evaluation.json").read_text())["warnings"] == [warning]
    assert write_results(tmp_path, stats | {"heldout_mse": 0.05}, tracking)["warnings"] == []


def test_the_report_says_per_track_what_a_learned_controller_changed_against_the_nominal():
    """Per track and on average, with the share of the nominal's gap to the friction circle closed,
    and that gap in points, the most a correction can buy."""

    def track(seed, score, lap, speed, corner, braking, gap=None):
        return dict(track_seed=seed, score=score, lap_time=lap, mean_speed=speed, corner_speed=corner,
                    braking_share=braking, gap_to_circle=gap)  # fmt: skip

    nominal = [track(1, 930.0, 14.0, 70.0, 44.0, 0.20, 0.6), track(2, 925.0, 15.0, 68.0, 40.0, 0.25, 0.8)]
    learned = [track(1, 931.5, 13.7, 71.0, 44.5, 0.18), track(2, 880.0, None, 60.0, 30.0, 0.30)]
    metrics = {
        "nominal": {"per_track": nominal, "mean_step_loss": 0.4, "mean_gap_to_circle": 0.7},
        "direct": {"per_track": learned, "mean_step_loss": 0.3},
        "pursuit": {"per_track": learned, "mean_step_loss": float("nan")},  # not linearized: left out
    }
    lines = versus_nominal(metrics)
    assert "| direct | 1 | +1.5 | -0.30 | +1.0 | +0.5 | 20% → 18% |" in lines
    assert "| direct | 2 | -45.0 | — | -8.0 | -10.0 | 25% → 30% |" in lines  # no lap: no lap-time change
    closed = "-0.300 (50% of the nominal's gap to the friction circle)"  # over track 1, the one both lapped
    assert f"| direct: mean | | -21.75 (ahead on 1/2) | {closed} | | | |" in lines
    assert not any(line.startswith("| pursuit") for line in lines)
    assert versus_nominal({"direct": metrics["direct"]}) == []  # nothing to compare with
    # The most a correction can buy: the nominal's 0.7 s to the friction circle at 5 points a second.
    ceiling = [line for line in lines if "0.70 s from the friction circle here" in line]
    assert ceiling and "about +3.5 points" in ceiling[0]
    metrics["nominal"]["mean_gap_to_circle"] = None  # no stack settings, so no circle: no claim
    assert not any("friction circle here" in line for line in versus_nominal(metrics))


def test_the_steer_command_leads_the_models_slip_by_steer_lead_times_its_rate(pedal_net):
    env = StateCarRacing()
    env.reset(seed=3)
    centre = track_centerline(env)
    for lead in (0.0, 0.035):
        stack = CarRacingStack(StackConfig(steer_lead=lead), pedal_net)
        stack.reset(centre)
        x, ydot, _ = car_state(env)
        for _ in range(3):  # the same state each time: only the lead differs
            step = stack(x, ydot)
        assert abs(step.u[1]) > 0.01  # the law does turn the wheels here
        assert step.command[0] == pytest.approx(steer_command(stack.beta + lead * step.u[1]))


def test_the_speed_up_is_held_to_the_engine_within_the_grip_the_measured_lateral_load_leaves(pedal_net):
    """traction: a ≤ accel_at(V)·√(1 − (a_lat/lateral_at(V))²), a_lat from the velocity's turn over the
    last step; the first step (nothing measured yet) allows the engine's whole speed-up."""
    angle = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    circle = 60.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    config = StackConfig(line="centre")
    stack = CarRacingStack(config, pedal_net)
    stack.reset(circle)
    speed, x = 50.0, np.array([60.0, 0.0, 0.5 * np.pi, 50.0, 0.0])
    assert stack._engine_limit(x, np.array([0.0, speed])) == pytest.approx(config.accel_at(speed))
    lateral = 0.6 * float(config.lateral_at(speed))  # turning left: the velocity gains −x
    turned = np.array([-lateral * GEOMETRY.dt, speed])
    expected = float(config.accel_at(speed)) * 0.8  # √(1 − 0.6²)
    assert stack._engine_limit(x, turned) == pytest.approx(expected, rel=1e-3)
    beyond = np.array([-2.0 * float(config.lateral_at(speed)) * GEOMETRY.dt, speed])
    assert stack._engine_limit(x, beyond) == 0.0  # past the grip: no speed-up at all
    # Held back behind its plan (the same state each step), the law asks ever more speed-up: with
    # traction the car gets the engine's, without it the ask itself.
    for traction in (True, False):
        held = CarRacingStack(dataclasses.replace(config, traction=traction), pedal_net)
        held.reset(circle)
        applied = [held(x, np.array([0.0, speed])).u[0] for _ in range(5)]
        if traction:
            assert_allclose(applied, config.accel_at(speed))
        else:
            assert applied[-1] > 2 * config.accel_at(speed)


def test_the_traction_limit_holds_the_command_so_a_correction_cannot_ask_the_rear_tyres_for_more(pedal_net):
    """traction bounds u (what the pedals are asked for), after any learned correction: a correction
    that adds +10 to the speed-up (the car gives less than the model) is held to the engine's too.
    Holding v's along-track part instead let least squares spin 2 of 50 validation tracks."""
    angle = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    circle = 60.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    config = StackConfig(line="centre")
    speed, x = 50.0, np.array([60.0, 0.0, 0.5 * np.pi, 50.0, 0.0])

    def more_speed_up(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.broadcast_to([10.0, 0.0], (*state.shape[:-1], 2)), np.zeros((*state.shape[:-1], 2, 2))

    law = LinearizingController(CARRACING_MODEL, config.controller, correction=more_speed_up)
    held = CarRacingStack(config, pedal_net, law)
    held.reset(circle)
    for _ in range(5):  # held back behind its plan: the tracker asks ever more speed-up
        step = held(x, np.array([0.0, speed]))
    assert step.clipped and step.u_cmd[0] > config.accel_at(speed) + 10.0
    assert step.u[0] == pytest.approx(config.accel_at(speed))
