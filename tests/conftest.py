import json
import os
from pathlib import Path

import pytest
import structlog
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", deadline=None, max_examples=200, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("dev", deadline=None, max_examples=100)
settings.load_profile("ci" if os.environ.get("CI") else "dev")

REPO = Path(__file__).resolve().parents[1]
BROAD_DIR = REPO.parent / "shared" / "data" / "broad"


@pytest.fixture
def broad_dir() -> Path:
    """The BROAD trials beside the repository; tests that need them skip when they are absent."""
    if not (BROAD_DIR / "data_mat").is_dir():
        pytest.skip(f"BROAD data not found at {BROAD_DIR}")
    return BROAD_DIR


@pytest.fixture(scope="session")
def t1_replayed(tmp_path_factory) -> tuple[Path, list[dict]]:
    """A simulated ``t1_rotation`` recording and its poses as ``tracker replay`` writes them (JSON
    lines), for the tests of the other output formats."""
    from tracker.cli import main

    d = tmp_path_factory.mktemp("t1")
    rec, jsonl = d / "t1.mcap", d / "t1.jsonl"
    assert main(["simulate", "--scenario", "t1_rotation", "--out", str(rec)]) == 0
    assert main(["replay", str(rec), "--out", str(jsonl), "--quiet"]) == 0
    return rec, [json.loads(line) for line in jsonl.read_text().splitlines()]


@pytest.fixture(autouse=True)
def _logging_left_as_found():
    """Logging is configured for the whole process (tracker.logs.configure_logging, the daemon's
    choice): a test that configures it (a command's main, a SIGHUP reload) binds it to the stream
    pytest captured for that test, which is closed after it, and a later in-process service's first
    line then failed with "I/O operation on closed file". Each test starts from structlog's defaults."""
    yield
    structlog.reset_defaults()
