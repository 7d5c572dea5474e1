"""Test-wide set-up: quiet structured logging (info and up, discarded; capture_logs still sees
info events), and artifacts under $VISTAD_TEST_ARTIFACTS (default ./artifacts)."""

from __future__ import annotations

import io
import os
from pathlib import Path

import pytest
import structlog


@pytest.fixture(autouse=True)
def _quiet_logs():
    structlog.configure(
        processors=[structlog.processors.add_log_level, structlog.processors.KeyValueRenderer()],
        wrapper_class=structlog.make_filtering_bound_logger(20),
        logger_factory=structlog.PrintLoggerFactory(file=io.StringIO()),
        cache_logger_on_first_use=False,
    )
    yield


@pytest.fixture
def artifacts_dir() -> Path:
    d = Path(os.environ.get("VISTAD_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "artifacts"))
    d.mkdir(parents=True, exist_ok=True)
    return d
