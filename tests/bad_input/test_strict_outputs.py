"""Every JSON / JSONL file the project writes parses with a strict parser (no NaN, Infinity or
-Infinity literals, which Python's json module writes by default and other parsers reject).

The main writers run for real: twin build, register, sim render, replay, and a short real-time
run of the simulated bench (its recording and its summary)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.bad_input.corpus import REPO, Good, config_text


def _no_constant(name: str):
    raise ValueError(f"non-standard JSON constant {name}")


def strict_parse(path: Path) -> int:
    """Parse a .json file or every line of a .jsonl file strictly; returns the number of documents."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".jsonl":
        assert text.endswith("\n"), f"{path}: last line not terminated"
        lines = text.splitlines()
        for i, line in enumerate(lines, 1):
            try:
                json.loads(line, parse_constant=_no_constant)
            except ValueError as e:
                raise AssertionError(f"{path}: line {i}: {e}") from None
        return len(lines)
    try:
        json.loads(text, parse_constant=_no_constant)
    except ValueError as e:
        raise AssertionError(f"{path}: {e}") from None
    return 1


def _json_files(d: Path) -> list[Path]:
    return sorted(p for p in d.rglob("*") if p.suffix in (".json", ".jsonl") and p.is_file())


def test_strict_parser_rejects_what_python_writes_by_default(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"t": float("nan")}))
    with pytest.raises(AssertionError, match="NaN"):
        strict_parse(p)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Good:
    return Good(tmp_path_factory.mktemp("strict-good"))


def test_command_outputs_are_strict_json(tmp_path, good: Good, capsys):
    from vistad.cli import main

    pts = tmp_path / "pts.csv"
    pts.write_text("".join(f"{i},{0.2 * i * i},0\n" for i in range(60)))
    runs = [
        ["twin", "build", str(pts), "-o", str(tmp_path / "twin.json")],
        ["register", "--twin", str(good.twin), "--fiducials", str(good.fiducials), "-o", str(tmp_path / "reg.json")],
        ["sim", "render", str(good.twin), "--registration", str(good.registration), "-o", str(tmp_path / "render"),
         "--frames", "6", "--drop", "0.3", "--distractor"],
        ["replay", str(good.frames), "--twin", str(good.twin), "--registration", str(good.registration), "-o", str(tmp_path / "states.jsonl"), "--quiet"],
    ]
    for argv in runs:
        assert main(argv) == 0, (argv, capsys.readouterr().err)
    files = _json_files(tmp_path)
    names = {p.name for p in files}
    assert {"twin.json", "reg.json", "states.jsonl", "truth.jsonl"} <= names, names
    for p in files:
        assert strict_parse(p) >= 1


@pytest.mark.realtime
@pytest.mark.slow
def test_bench_recording_and_summary_are_strict_json(tmp_path, good: Good):
    """A short real-time run of the simulated bench: its recording and summary."""
    rec = tmp_path / "rec.jsonl"
    cfg = tmp_path / "vistad.toml"
    cfg.write_text(config_text(good).replace(json.dumps(str(good.root / "run" / "vistad-{session}.jsonl")), json.dumps(str(rec)))
                   .replace("max_run_s = 900.0", "max_run_s = 2.5"))
    summary = tmp_path / "summary.json"
    p = subprocess.run([sys.executable, "-c", "import sys; from vistad.cli import main; sys.exit(main())", "run", "-c", str(cfg),
                        "--summary", str(summary), "--log-level", "warning"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=str(REPO))
    assert summary.exists(), p.stderr
    assert strict_parse(summary) == 1
    assert strict_parse(rec) >= 10, p.stderr
    s = json.loads(summary.read_text())
    assert s["frames"] >= 10 and s["result"] == "time_limit"
    # the shutdown hold the daemon sends its outputs is in the recording, after the last frame
    events = [json.loads(x) for x in rec.read_text().splitlines()]
    holds = [i for i, e in enumerate(events) if e.get("event") == "hold" and e.get("reason") == "shutdown"]
    assert holds and holds[-1] > max(i for i, e in enumerate(events) if "frame" in e)
