"""Test-wide set-up: quiet structured logging (info and up, discarded; capture_logs still sees
info events), artifacts under $VISTAD_TEST_ARTIFACTS (default ./artifacts), and required tools.

Required tools: a test that needs an external program (chromium, chromedriver, systemd-analyze)
or an optional module says so with ``@pytest.mark.requires_tool("chromedriver", hint=...)`` /
``@pytest.mark.requires_module("selenium")`` (or calls :func:`require_tool` inside). Where the
tool is missing the test is skipped with the hint, except in CI (``CI=true``), where it FAILS:
a green CI means those tests really ran. A name may list alternatives: ``"chromium|chromium-browser"``.
"""

from __future__ import annotations

import importlib.util
import io
import os
import shutil
from pathlib import Path

import pytest
import structlog


def in_ci() -> bool:
    """True under CI (``CI`` set to true/1/yes, as GitHub Actions, GitLab and .ci/run do)."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def find_tool(name: str) -> str | None:
    """The path of the first of ``name``'s ``|``-separated alternatives found on PATH."""
    for alt in name.split("|"):
        path = shutil.which(alt.strip())
        if path:
            return path
    return None


def _missing(what: str, names: list[str], hint: str) -> None:
    reason = f"{what} {', '.join(names)} not installed" + (f" ({hint})" if hint else "")
    if in_ci():
        pytest.fail(f"CI=true and {reason}: in CI this test must run, not skip", pytrace=False)
    pytest.skip(reason)


def require_tool(name: str, hint: str = "") -> str:
    """The tool's path; skip (fail under CI) when it is missing."""
    path = find_tool(name)
    if path is None:
        _missing("required tool", [name], hint)
    return path  # type: ignore[return-value]


def require_module(name: str, hint: str = "") -> None:
    """Skip (fail under CI) when the Python module cannot be imported."""
    if importlib.util.find_spec(name) is None:
        _missing("required Python module", [name], hint or f"pip install {name}")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "requires_tool(*names, hint=''): external programs the test needs; skip where missing, fail under CI=true")
    config.addinivalue_line("markers", "requires_module(*names, hint=''): Python modules the test needs; skip where missing, fail under CI=true")


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("requires_tool"):
        missing = [n for n in mark.args if find_tool(n) is None]
        if missing:
            _missing("required tool", missing, mark.kwargs.get("hint", ""))
    for mark in item.iter_markers("requires_module"):
        missing = [n for n in mark.args if importlib.util.find_spec(n) is None]
        if missing:
            _missing("required Python module", missing, mark.kwargs.get("hint", ""))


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
