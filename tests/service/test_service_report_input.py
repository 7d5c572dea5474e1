"""`vistad report` on recordings with wrong field types or non-object lines: one line
`vistad: error: ...` naming the file, the line and the field; exit 2; no output file."""

from __future__ import annotations

import json

import pytest

from vistad.cli import main

GOOD = {"frame": 0, "t": 1.0, "state": {"milestone": 0, "s_mm": 1.0}, "latency_ms": {"end_to_end": 5.0}, "supervisor": "NAVIGATING"}


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        ({**GOOD, "latency_ms": "fast"}, ["line 2", "'latency_ms'", "expected an object"]),
        ({**GOOD, "latency_ms": {"end_to_end": "5 ms"}}, ["line 2", "latency_ms.end_to_end", "number of milliseconds"]),
        ({**GOOD, "state": [1, 2]}, ["line 2", "'state'", "expected an object"]),
        ({**GOOD, "truth": 3}, ["'truth'"]),
        ({**GOOD, "command": "go"}, ["'command'"]),
        ({**GOOD, "supervisor": 7}, ["'supervisor'", "a string"]),
        ({**GOOD, "dose_mgy": "lots"}, ["'dose_mgy'", "a number"]),
        ({**GOOD, "detection": True}, ["'detection'"]),
        ([1, 2, 3], ["line 2", "a JSON list", "expected an object"]),
        ("just a string", ["line 2", "a JSON str"]),
    ],
)
def test_wrong_types_are_one_line_naming_the_field(tmp_path, capsys, bad, words):
    rec = tmp_path / "rec.jsonl"
    rec.write_text(json.dumps(GOOD) + "\n" + json.dumps(bad) + "\n")
    out = tmp_path / "report.html"
    rc = main(["report", str(rec), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vistad: error: ") and str(rec) in lines[0], err
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not out.exists()


def test_a_good_recording_still_reports(tmp_path):
    rec = tmp_path / "rec.jsonl"
    rec.write_text("".join(json.dumps({**GOOD, "frame": i, "t": 1.0 + i / 15}) + "\n" for i in range(30)))
    out = tmp_path / "report.html"
    assert main(["report", str(rec), "-o", str(out)]) == 0
    assert out.read_text().startswith("<!")
