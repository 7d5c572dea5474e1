"""tests/conftest.py's requires_tool mark: a missing tool skips a test, except under CI=true,
where the test fails (a green CI means the browser and unit-file tests really ran)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.bad_input.corpus import REPO
from tests.conftest import find_tool, in_ci

TEST = '''
import pytest
from tests.conftest import require_tool

@pytest.mark.requires_tool("vistad-no-such-tool-xyz", hint="apt-get install nothing")
def test_marked():
    pass

def test_called():
    require_tool("vistad-no-such-tool-xyz|also-missing-abc")

@pytest.mark.requires_tool("sh|bash")
def test_present():
    pass
'''


def _run(tmp_path, ci: str | None) -> subprocess.CompletedProcess:
    (tmp_path / "conftest.py").write_text("from tests.conftest import *  # noqa: F403 - the hooks and marks\n")
    (tmp_path / "test_tools.py").write_text(TEST)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PYTHONPATH"] = str(REPO)
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA", "--rootdir", str(tmp_path), str(tmp_path)],
                          capture_output=True, text=True, env=env, cwd=str(tmp_path), timeout=120)


def test_missing_tool_skips_outside_ci(tmp_path):
    p = _run(tmp_path, None)
    assert p.returncode == 0, p.stdout
    assert "1 passed, 2 skipped" in p.stdout and "vistad-no-such-tool-xyz not installed (apt-get install nothing)" in p.stdout


@pytest.mark.parametrize("ci", ["true", "1"])
def test_missing_tool_fails_under_ci(tmp_path, ci):
    p = _run(tmp_path, ci)
    assert p.returncode == 1, p.stdout
    # the mark fails the test in its setup (an error), the call inside it fails the test
    assert "1 failed, 1 passed, 1 error" in p.stdout and p.stdout.count("in CI this test must run, not skip") >= 2


def test_helpers(monkeypatch):
    monkeypatch.setenv("CI", "true")
    assert in_ci()
    monkeypatch.setenv("CI", "false")
    assert not in_ci()
    assert find_tool("vistad-no-such-tool-xyz|sh") is not None
