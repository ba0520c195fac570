"""Fixtures the tests share (helpers live in tests/helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers import FIXTURES


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: takes over a few seconds (make test-fast skips these)")


@pytest.fixture
def fixture_log() -> Path:
    path = FIXTURES / "bicycle_small.mcap"
    assert path.is_file(), "run python tests/fixtures/make_fixtures.py to regenerate the fixture logs"
    return path
