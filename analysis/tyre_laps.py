"""Laps of the car with real tyres, driven closed loop through exported laws (issue #39, item 4).

The car is CommonRoad's single-track model with Pacejka tyres (:mod:`collectors.plants.single_track`)
with the steering servo and the IMU of the recorded drives (:mod:`collectors.recorded.tyre_drive`).
Every ``dt`` seconds (the imported log's grid) the stack reads the car's state at its centre of
gravity, the reference of the lap (:func:`collectors.racing.road.lap_reference`) gives ξ_ref and the
feed-forward, the continuous LQR tracker asks v = v_ref − K (ξ − ξ_ref), and the law, an ONNX graph
from ``lfbl-learn law`` run on onnxruntime, answers u = (a, β̇): the acceleration is held over the
step and the commanded slip angle β is integrated into the steering angle the servo turns to, as the
import reads a car's commands (``collectors.recorded.state``). Every law drives every road at every
grip fraction in one batch of cars.

The state the law sees is the true one (no estimator: what the car's odometry measures with its
noise removed) and the IMU's accelerations with the recorded drives' bias; signals the drives did
not record (roll, wheel speeds, CarRacing's lag) are NaN, as on an imported log.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collectors.control.planner import TrackerConfig, tracker_gain
from collectors.plants.bicycle import BicycleParams
from collectors.plants.single_track import CarParams, engine_accel, servo_rate
from collectors.plants.tyre_car import TyreCar
from collectors.racing.road import LapReference, Road, lap_reference, road, speed_profile
from collectors.recorded.state import slip_angle_of_steering
from collectors.recorded.tyre_drive import SIM_DT, TyreDrive
from lfbl_data.errors import LfblError

GRIPS = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


@dataclass(frozen=True)
class LapsConfig:
    """Which roads, at which fractions of the tyres' grip, and what ends a lap."""

    tracks: int = 20
    """roads, seeds ``seed`` … ``seed + tracks − 1``"""
    seed: int = 33000
    """the first road's seed (the recorded drives are not on roads: every road is unseen)"""
    grips: tuple[float, ...] = GRIPS
    """fractions of the tyres' grip μ g (μ: the tyres' peak friction p_dy1) the laps corner and brake
    at"""
    vehicle: int = 2
    """the ``vehiclemodels`` parameter set (2: the BMW 320i of the recorded drives)"""
    model: str = "std"
    """the tyre model the laps are driven on: std, the single-track drift model; mb, the multi-body
    model (:mod:`collectors.plants.tyre_car`)"""
    dt: float = 0.02
    """the law's step [s] (the import's grid: examples/import/ros2_tyre_car.toml's 50 Hz)"""
    top_speed: float = 30.0
    """the profile's top speed [m/s]"""
    longitudinal: float = 0.1
    """the friction ellipse's longitudinal axis as a fraction of its lateral one, for the speed profile
    and the tracker's v alike: braking into a bend unloads the rear tyres and, with the steering
    servo's lag, spins this car; chosen on development roads 900–907 for the nominal law alone (the
    largest of 0.5, 0.35, 0.25, 0.15, 0.1, 0.05 at which it completes every lap up to 80 % of the grip:
    0.5 completed 1 of 8 at 70 % and none at 80 %; docs/experiments/tyres.md)"""
    spin_slip: float = 0.5
    """a slip angle |β| [rad] beyond which the car has spun: the lap ends there"""
    abort_distance: float = 10.0
    """a distance from the centreline [m] beyond which the car is lost: the lap ends there"""
    car_half_width: float = 0.8
    """half the car's width [m]: off the road when its centre is farther out than the road's half
    width less this"""
    tracker: TrackerConfig = field(
        default_factory=lambda: TrackerConfig(position_weight=10, velocity_weight=10)
    )
    """the LQR tracker's weights: gentler than the CarRacing stack's (Q = 100, 10), which the steering
    servo's and the tyres' lag make ring on this car"""
    imu_bias: tuple[float, float] = field(default=TyreDrive().imu_bias[:2])
    """the IMU's bias on (a_x, a_y) [m/s²], the recorded drives'"""


class OnnxLaw:
    """A law from ``lfbl-learn law`` on onnxruntime: u from named signals and v."""

    def __init__(self, path: Path) -> None:
        import onnx
        import onnxruntime

        try:
            graph = onnx.load(str(path), load_external_data=False)
        except Exception as error:  # onnx raises DecodeError and others for a damaged file
            name = type(error).__name__
            raise LfblError(f"'{path}' is not an ONNX graph ({name}): export it again") from None
        meta = {p.key: p.value for p in graph.metadata_props}
        if "lfbl.columns" not in meta or "lfbl.model" not in meta:
            raise LfblError(
                f"'{path}' is not a law from lfbl-learn law (no lfbl.columns metadata): export it"
            )
        self.path, self.columns = path, json.loads(meta["lfbl.columns"])
        self.model = json.loads(meta["lfbl.model"])
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def __call__(self, signals: dict[str, np.ndarray], v: np.ndarray) -> np.ndarray:
        rows = len(v)
        x = np.column_stack([signals.get(name, np.full(rows, np.nan)) for name in self.columns])
        return self.session.run(None, {"x": x.astype(np.float64), "v": v.astype(np.float64)})[0]


@dataclass
class Roads:
    """The roads stacked for a batch of cars (padded to the longest)."""

    points: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    arc: np.ndarray
    count: np.ndarray
    length: np.ndarray
    half_width: float

    @classmethod
    def of(cls, roads: list[Road]) -> Roads:
        n = max(len(r.points) for r in roads)

        def pad(name: str) -> np.ndarray:
            return np.stack([np.resize(getattr(r, name), (n, *getattr(r, name).shape[1:])) for r in roads])

        return cls(
            pad("points"), pad("tangent"), pad("normal"), pad("arc"),
            np.array([len(r.points) for r in roads]), np.array([r.length for r in roads]),
            roads[0].half_width,
        )  # fmt: skip


def grip_of(p: CarParams) -> float:
    """μ g [m/s²]: the tyres' peak lateral friction times gravity."""
    return p.tire.p_dy1 * 9.81


def references(roads: list[Road], config: LapsConfig, p: CarParams) -> dict[tuple[int, float], LapReference]:
    """The lap reference of each road at each grip fraction."""

    out = {}
    for i, r in enumerate(roads):
        for grip in config.grips:
            profile = speed_profile(
                r, grip * grip_of(p), config.top_speed, lambda v: engine_accel(v, p), config.longitudinal
            )
            out[i, grip] = lap_reference(r, profile, config.dt)
    return out


def within_grip(v: np.ndarray, heading: np.ndarray, grip: float, longitudinal: float) -> np.ndarray:
    """v held to the tyres' friction ellipse: in the linearized car v is the centre of gravity's
    acceleration, so its part across the heading is held to ``grip`` and its part along it to what
    the ellipse of longitudinal axis ``longitudinal`` · ``grip`` leaves there (the speed profile's
    ellipse, :func:`collectors.racing.road.speed_profile`: braking hard in a bend spins the car)."""
    c, s = np.cos(heading), np.sin(heading)
    along, across = c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]
    across = np.clip(across, -grip, grip)
    room = longitudinal * grip * np.sqrt(np.maximum(0.0, 1.0 - (across / grip) ** 2))
    along = np.clip(along, -room, room)
    return np.column_stack([c * along - s * across, s * along + c * across])


def start_state(r: Road, speed: float, p: CarParams) -> np.ndarray:
    """The car on the road's first point, along it at ``speed``, steered and turning as the bend there
    asks of a kinematic car, as (x, y, δ, V, ψ, ψ̇, β) (:meth:`TyreCar.from_planar` rolls its wheels)."""
    kappa = r.curvature[0]
    delta = np.arctan(p.wheelbase * kappa)
    psi = np.arctan2(r.tangent[0, 1], r.tangent[0, 0])
    return np.array([*r.points[0], delta, speed, psi, speed * kappa, 0.0])


@dataclass
class Cars:
    """A batch of cars on their laps: the plant's state, the commands held, and what is scored."""

    x: np.ndarray
    car: TyreCar
    beta_cmd: np.ndarray
    delta_cmd: np.ndarray
    inputs: np.ndarray
    """the (steering rate, acceleration) the car last got"""
    prev_u: np.ndarray
    index: np.ndarray
    """each car's nearest road point"""
    base: np.ndarray
    """the arc length of the laps already behind each car's nearest point"""
    running: np.ndarray
    finished: np.ndarray = field(init=False)
    spun: np.ndarray = field(init=False)
    lost: np.ndarray = field(init=False)
    lap_time: np.ndarray = field(init=False)
    off_road: np.ndarray = field(init=False)
    sums: np.ndarray = field(init=False)
    """per car: steps scored, Σ lateral², Σ along², max |lateral|, max |along|"""

    def __post_init__(self) -> None:
        n = len(self.x)
        self.finished, self.spun, self.lost = (np.zeros(n, dtype=bool) for _ in range(3))
        self.lap_time, self.off_road, self.sums = np.full(n, np.nan), np.zeros(n), np.zeros((n, 5))


def slip_of_steering(delta: np.ndarray, model: dict) -> np.ndarray:
    """β of a steering angle, as the import reads it (the law's model from its metadata)."""
    return slip_angle_of_steering(delta, BicycleParams(**model))


def steering_of_slip(beta: np.ndarray, model: dict) -> np.ndarray:
    """The steering angle whose kinematic slip angle is β (:func:`slip_of_steering`'s inverse)."""
    return np.arctan((model["l_f"] + model["l_r"]) / model["l_r"] * np.tan(beta))


def signals(cars: Cars, config: LapsConfig) -> dict[str, np.ndarray]:
    """What the law reads, by its columns' names (lfbl.columns), for the running cars."""
    x = cars.x[cars.running]
    planar = cars.car.planar(x)
    speed, beta, yaw_rate = planar["v"], planar["beta"], planar["r"]
    imu = cars.car.body_acceleration(x, cars.inputs[cars.running]) + np.asarray(config.imu_bias)
    return {
        "p_x": planar["x"], "p_y": planar["y"], "psi": np.mod(planar["psi"] + np.pi, 2 * np.pi) - np.pi,
        "V": speed, "beta": cars.beta_cmd[cars.running],
        "measured.yaw_rate": yaw_rate,
        "measured.lateral_velocity": speed * np.sin(beta),
        "measured.beta_velocity": beta,
        "measured.beta_steering": cars.beta_cmd[cars.running],
        "measured.steering": cars.delta_cmd[cars.running],
        "measured.prev_accel": cars.prev_u[cars.running, 0],
        "measured.prev_slip_rate": cars.prev_u[cars.running, 1],
        "measured.accel_x": imu[:, 0], "measured.accel_y": imu[:, 1],
    }  # fmt: skip


def where_on_road(cars: Cars, roads: Roads, track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each car's signed distance left of the centreline and its arc length along the laps, from the
    nearest road point searched near the last one (a lap's start and end are the same place)."""
    count = roads.count[track]
    window = np.mod(cars.index[:, None] + np.arange(-10, 60), count[:, None])
    position = cars.x[:, None, :2]
    near = roads.points[track[:, None], window]
    best = window[np.arange(len(window)), np.argmin(np.sum((near - position) ** 2, axis=2), axis=1)]
    wrapped = best < cars.index - count // 2  # passed the lap's start line
    cars.base += np.where(wrapped, roads.length[track], 0.0)
    cars.index = best
    offset = cars.x[:, :2] - roads.points[track, best]
    lateral = np.sum(offset * roads.normal[track, best], axis=1)
    along = cars.base + roads.arc[track, best] + np.sum(offset * roads.tangent[track, best], axis=1)
    return lateral, along


def _stacked(refs: list[LapReference]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The references' ξ, feed-forward and arc length per car, each held at its last value past its
    end: (cars, steps, 4), (cars, steps, 2), (cars, steps)."""
    steps = max(len(r.s) for r in refs)

    def pad(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a, np.repeat(a[-1:], steps - len(a), axis=0)])

    return (
        np.stack([pad(r.xi) for r in refs]),
        np.stack([pad(r.a) for r in refs]),
        np.stack([pad(r.s) for r in refs]),
    )


def _command(cars: Cars, u: np.ndarray, model: dict, p: CarParams, dt: float) -> np.ndarray:
    """Integrate the commanded slip angle by the law's β̇ (within the steering's lock) and return the
    steering angles commanded at the start of the step (the servo is led from them to the new ones)."""
    run = cars.running
    lock = slip_of_steering(np.asarray(p.steer_max), model)
    before = cars.delta_cmd[run].copy()
    cars.beta_cmd[run] = np.clip(cars.beta_cmd[run] + dt * u[:, 1], -lock, lock)
    cars.delta_cmd[run] = steering_of_slip(cars.beta_cmd[run], model)
    cars.prev_u[run] = u
    return before


def _score(cars: Cars, roads: Roads, track: np.ndarray, s_ref: np.ndarray, t: float, config: LapsConfig):
    """Score the running cars after a step at time ``t``: tracking errors, time off the road, and
    whether each has finished its lap, spun or got lost."""
    with np.errstate(invalid="ignore", over="ignore"):  # an overflowed car's inf and NaN end it below
        lateral, along = where_on_road(cars, roads, track)
        beta = cars.car.planar(cars.x)["beta"]
    run = cars.running
    error = along - s_ref
    cars.sums[run, :3] += np.column_stack([np.ones(run.sum()), lateral[run] ** 2, error[run] ** 2])
    cars.sums[run, 3] = np.maximum(cars.sums[run, 3], np.abs(lateral[run]))
    cars.sums[run, 4] = np.maximum(cars.sums[run, 4], np.abs(error[run]))
    cars.off_road[run & (np.abs(lateral) > roads.half_width - config.car_half_width)] += config.dt
    # a state the model overflowed (inf, NaN) is a spin, never a finish: an inf position is "past" the line
    finite = np.isfinite(cars.x).all(axis=1)
    done = run & finite & (along >= roads.length[track])
    cars.finished |= done
    cars.lap_time[done] = t
    upright = np.abs(beta) <= config.spin_slip
    cars.spun |= run & ~done & ~(finite & upright)
    cars.lost |= run & ~done & ~(np.abs(lateral) <= config.abort_distance)
    cars.running &= ~(cars.finished | cars.spun | cars.lost)


def drive_laps(laws: dict[str, OnnxLaw], config: LapsConfig, progress=None) -> list[dict]:
    """Every law around every road at every grip fraction, one car each, all in one batch; per car
    what :func:`lap_row` reports. ``progress(done, total)`` is called as the batch steps."""
    car = TyreCar.of(config.model, config.vehicle)
    p = car.params
    model = next(iter(laws.values())).model
    if any(law.model != model for law in laws.values()):
        raise LfblError("the laws were exported for different models: export them from the same log")
    roads = [road(config.seed + i) for i in range(config.tracks)]
    refs = references(roads, config, p)
    cases = [(name, i, grip) for name in laws for i in range(config.tracks) for grip in config.grips]
    track = np.array([i for _, i, _ in cases])
    xi_ref, a_ref, s_ref = _stacked([refs[i, grip] for _, i, grip in cases])
    starts = [start_state(roads[i], float(np.hypot(*refs[i, g].xi[0, [1, 3]])), p) for _, i, g in cases]
    x0 = car.from_planar(np.stack(starts))
    n = len(cases)
    cars = Cars(
        x=x0, car=car, beta_cmd=slip_of_steering(x0[:, 2], model), delta_cmd=x0[:, 2].copy(),
        inputs=np.zeros((n, 2)), prev_u=np.zeros((n, 2)), index=np.zeros(n, dtype=int), base=np.zeros(n),
        running=np.ones(n, dtype=bool),
    )  # fmt: skip
    gain, owner = tracker_gain(config.tracker), np.array([name for name, _, _ in cases])
    stacked, substeps = Roads.of(roads), max(1, round(config.dt / SIM_DT))
    for k in range(xi_ref.shape[1] - 1):
        if not cars.running.any():
            break
        run = cars.running
        planar = car.planar(cars.x[run])
        heading = planar["psi"] + planar["beta"]
        xi = np.column_stack(
            [planar["x"], planar["v"] * np.cos(heading), planar["y"], planar["v"] * np.sin(heading)]
        )
        v = a_ref[run, k] - (xi - xi_ref[run, k]) @ gain.T
        v = within_grip(v, heading, grip_of(p), config.longitudinal)
        seen = signals(cars, config)
        u = np.empty((run.sum(), 2))
        for name, law in laws.items():
            mine = owner[run] == name
            if mine.any():
                u[mine] = law({c: s[mine] for c, s in seen.items()}, v[mine])
        cars.lost[np.flatnonzero(run)[~np.isfinite(u).all(axis=1)]] = True
        u = np.nan_to_num(u)
        before = _command(cars, u, model, p, config.dt)
        # a law that drives the car where the model cannot integrate it (the multi-body model
        # overflows) leaves it NaN: the scorer ends that lap as a spin, without a warning per operation
        with np.errstate(over="ignore", invalid="ignore"):
            for j in range(substeps):
                command = before + (j / substeps) * (cars.delta_cmd[run] - before)
                cars.inputs[run] = np.column_stack([servo_rate(command, cars.x[run], p), u[:, 0]])
                cars.x[run] = car.step(cars.x[run], cars.inputs[run], config.dt / substeps)
        cars.running &= ~cars.lost
        _score(cars, stacked, track, s_ref[:, k + 1], (k + 1) * config.dt, config)
        if progress is not None:
            progress(k + 1, xi_ref.shape[1] - 1)
    return [lap_row(cars, c, case, refs, roads) for c, case in enumerate(cases)]


def lap_row(cars: Cars, c: int, case: tuple[str, int, float], refs: dict, roads: list[Road]) -> dict:
    """One car's lap: the law, road seed and grip fraction; whether it finished, spun or got lost;
    RMS and largest lateral and along-track error [m] over the steps it drove; lap time, the
    reference's and the time off the road [s]."""
    name, i, grip = case
    count, lateral2, along2, lateral_max, along_max = cars.sums[c]
    return {
        "law": name, "road": roads[i].seed, "grip": grip,
        "finished": bool(cars.finished[c]), "spun": bool(cars.spun[c]), "lost": bool(cars.lost[c]),
        "rms_lateral": float(np.sqrt(lateral2 / max(count, 1))), "max_lateral": float(lateral_max),
        "rms_along": float(np.sqrt(along2 / max(count, 1))), "max_along": float(along_max),
        "lap_time": None if np.isnan(cars.lap_time[c]) else float(cars.lap_time[c]),
        "reference_lap_time": refs[i, grip].lap_time, "off_road_s": float(cars.off_road[c]),
    }  # fmt: skip
