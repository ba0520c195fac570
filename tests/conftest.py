"""Fixtures the tests share (helpers live in tests/helpers.py)."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

# numba keys each compiled function's cache by its own file alone, and multi_body.py's compiled code
# calls single_track.py's: after an edit to single_track.py the multi-body model would run from a
# stale cache. The tests keep their cache under a digest of both files (set before numba is imported).
_PLANTS = Path(__file__).parents[1] / "collectors" / "plants"
_DIGEST = hashlib.sha256(b"".join((_PLANTS / f).read_bytes() for f in ("single_track.py", "multi_body.py")))
os.environ["NUMBA_CACHE_DIR"] = str(Path(tempfile.gettempdir()) / f"lfbl-numba-{_DIGEST.hexdigest()[:16]}")

import pytest  # noqa: E402

from tests.helpers import FIXTURES  # noqa: E402


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: takes over a few seconds (make test-fast skips these)")


@pytest.fixture
def fixture_log() -> Path:
    path = FIXTURES / "bicycle_small.mcap"
    assert path.is_file(), "run python tests/fixtures/make_fixtures.py to regenerate the fixture logs"
    return path


@pytest.fixture(scope="session")
def nominal_law(tmp_path_factory):
    """The tyre car's nominal law as an ONNX graph, exported from one imported 8 s bag (built once a
    session: the laps' and the gain scan's tests drive it; they share an xdist group)."""
    from analysis.tyre_laps import OnnxLaw
    from collectors.recorded.import_log import import_recording
    from collectors.recorded.mapping import ImportMap
    from collectors.recorded.tyre_drive import TyreDrive, drive, measurements, write_bag
    from learners.law_export import write_law
    from lfbl_data.config import load_config
    from tests.helpers import ROOT

    d = tmp_path_factory.mktemp("laps")
    config = TyreDrive(cars=1, seconds=8.0, seed=5)
    write_bag(d / "bag", measurements(config, drive(config), 0))
    mapping = load_config(ImportMap, ROOT / "examples" / "import" / "ros2_tyre_car.toml", [])
    import_recording("ros2", d / "bag", mapping, d / "drive.mcap")
    write_law(None, d / "drive.mcap", d / "nominal.onnx")
    return OnnxLaw(d / "nominal.onnx")
