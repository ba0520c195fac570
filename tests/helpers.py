"""Helpers the tests share: paths, small rollouts, closed forms and running the real CLIs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from collectors.collection.policies import RandomBallPolicy
from collectors.collection.rollout import Episodes, SimulatedPlant, episode_seeds, rollout
from collectors.control.controller import ControllerConfig, LinearizingController
from collectors.plants.bicycle import BicycleParams, InitialStateBox, InputLimits

FIXTURES = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]
WIDE = InputLimits(accel=100.0, slip_rate=100.0)
"""Limits wide enough that no clipping interferes with exactness checks."""


def run_batch(plant: BicycleParams, model: BicycleParams, n: int = 8, steps: int = 100, seed: int = 0, **kw):
    """A small rollout with wide limits, so no clipping interferes with exactness checks."""
    controller = LinearizingController(model, ControllerConfig(), **kw)
    return rollout(
        SimulatedPlant(plant, 0.02, WIDE),
        controller,
        RandomBallPolicy(v_max=1.0),
        Episodes(episode_seeds(seed, 0, n), steps, InitialStateBox(V=(1.0, 3.0))),
    )


def jerk(x: np.ndarray, u: np.ndarray, p: BicycleParams) -> np.ndarray:
    """d/dt ÿ with u held, in closed form (derived in tests/test_controller.py's docstring)."""
    psi, speed, beta = x[..., 2], x[..., 3], x[..., 4]
    theta = psi + beta
    e = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    e_perp = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    accel = p.accel_gain * u[..., 0] - p.drag * speed
    slip_rate = p.slip_rate_gain * u[..., 1]
    theta_dot = speed / p.l_r * np.sin(beta) + slip_rate
    theta_ddot = (accel * np.sin(beta) + speed * np.cos(beta) * slip_rate) / p.l_r
    along = -p.drag * accel - speed * theta_dot**2
    across = 2 * accel * theta_dot + speed * theta_ddot
    return along[..., None] * e + across[..., None] * e_perp


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``python -m MODULE ARGS`` from the repository root, capturing its output."""
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )


def check_against_schemas(path: Path) -> dict[str, list]:
    """Every message of a log under the format's schema for its topic, decoded by libraries that are
    not lfbl's: a JSON payload validated by ``jsonschema``, a CDR payload (a raw topic's under the
    ros2msg schema the file embeds) decoded by ``mcap-ros2-support``. Returns the decoded messages by
    topic."""
    import json

    import jsonschema
    from mcap.decoder import DecoderFactory as BaseFactory
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from lfbl_data import raw as lfbl_raw
    from lfbl_data import schema as lfbl_schema

    class JsonDecoder(BaseFactory):
        def decoder_for(self, message_encoding, schema):
            return json.loads if message_encoding == "json" else None

    decoded: dict[str, list] = {}
    validators: dict[bytes, jsonschema.Draft7Validator] = {}

    def validate(value, schema_data: bytes) -> None:
        if schema_data not in validators:
            validators[schema_data] = jsonschema.Draft7Validator(json.loads(schema_data))
        validators[schema_data].validate(value)

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoder()], validate_crcs=True)
        for sch, channel, _, value in reader.iter_decoded_messages(log_time_order=False):
            if lfbl_schema.is_raw_topic(channel.topic):
                assert lfbl_schema.is_raw_title(sch.name) and channel.message_encoding == "cdr"
                assert (sch.encoding, sch.name) == (
                    "ros2msg",
                    lfbl_raw.RawLayout.of_channel(channel.topic, channel.metadata).schema_name,
                )
            else:
                spec = lfbl_schema.TOPICS[channel.topic]
                assert (sch.name, sch.encoding, sch.data) == (spec.name, spec.encoding, spec.data), (
                    channel.topic
                )
                assert channel.message_encoding == spec.message_encoding, channel.topic
                if spec.encoding == "jsonschema":
                    assert json.loads(sch.data) == lfbl_schema.JSON_SCHEMAS[channel.topic]
                    validate(value, sch.data)
            decoded.setdefault(channel.topic, []).append(value)
    return decoded
