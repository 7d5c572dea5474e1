"""`vistad replay` end to end on a sequence rendered by `vistad sim render` (DESIGN.md's format)."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TWIN = REPO / "etc/phantoms/helix/twin.json"
REG = REPO / "etc/phantoms/helix/registration.json"


def vistad(*args):
    return subprocess.run([sys.executable, "-m", "vistad.cli", *map(str, args)], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("render")
    r = vistad("sim", "render", TWIN, "--registration", REG, "--trajectory", "forward-back", "-o", out,
               "--frames", "90", "--drop", "0.05", "--distractor", "--fiducials", "--seed", "11")
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.parametrize("localizer", ["milestone", "kalman"])
def test_replay_writes_one_line_per_frame_with_the_stable_fields(rendered, tmp_path, localizer):
    states = tmp_path / "states.jsonl"
    r = vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", REG, "--truth", rendered / "truth.jsonl",
               "--localizer", localizer, "--summary", "-o", states)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(l) for l in states.read_text().splitlines()]
    delivered = [json.loads(l) for l in (rendered / "truth.jsonl").read_text().splitlines() if not json.loads(l)["dropped"]]
    assert len(lines) == len(delivered)
    for key in ("frame", "t", "detection", "milestone", "s_mm", "position_mm", "tangent"):
        assert key in lines[0]
    assert set(lines[5]["detection"]) == {"u", "v", "confidence"}
    summary = json.loads(r.stdout)
    assert summary["detection_rate_visible"] >= 0.99
    assert summary["false_detections"] == 0
    assert summary["milestone_agreement"] >= 0.98 and summary["milestone_max_off"] <= 1
    assert summary["error_px"]["mean"] < 1.0


def test_replay_bad_inputs_are_one_line_errors(tmp_path, rendered):
    r = vistad("replay", tmp_path / "nope.avi", "--twin", TWIN, "--registration", REG, "-o", tmp_path / "s.jsonl")
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr
    r = vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", REG, "--roi", "5,5,1,1", "-o", tmp_path / "s.jsonl")
    assert r.returncode == 2 and "--roi" in r.stderr
    r = vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", REG, "--detector", "nope", "-o", tmp_path / "s.jsonl")
    assert r.returncode == 2 and "choices" in r.stderr
    assert not (tmp_path / "s.jsonl").exists()
    bad = tmp_path / "reg.json"
    bad.write_text(json.dumps({"model": "perspective", "image_size": [1024, 1024], "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "t": [0, 0, 1]}))
    r = vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", bad, "-o", tmp_path / "s.jsonl")
    assert r.returncode == 2 and "not a rotation" in r.stderr


def _one_line_error(r, *needles):
    assert r.returncode == 2, r.stderr
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("vistad: error:") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.mark.parametrize("fps", ["nan", "-15", "0", "inf", "fast"])
def test_replay_refuses_a_bad_fps(rendered, tmp_path, fps):
    out = tmp_path / "s.jsonl"
    _one_line_error(vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", REG, "--fps", fps, "-o", out), "--fps", fps)
    assert not out.exists()


def test_replay_input_classes_are_one_line_errors(rendered, tmp_path):
    out = tmp_path / "s.jsonl"
    video = rendered / "video.avi"
    cases = []  # (arguments, needles): independent processes, run two at a time (each pays the imports)
    # an ROI that does not overlap the image
    cases.append((("--twin", TWIN, "--registration", REG, "--roi", "5000,5000,6000,6000", "-o", out), ("--roi", "does not overlap")))
    # frames of another size than the registration's image_size: both sizes, both files
    reg = json.loads(REG.read_text())
    w, h = reg["image_size"]
    small = tmp_path / "reg-small.json"
    small.write_text(json.dumps({**reg, "image_size": [w // 2, h // 2]}))
    cases.append((("--twin", TWIN, "--registration", small, "-o", out), (f"{w}x{h}", f"{w // 2}x{h // 2}", str(small), "video.avi")))
    # truth lines that are not objects, or fields of the wrong type
    for i, (text, needle) in enumerate((("[1, 2]\n", "expected a JSON object"), ('{"t": "soon"}\n', "field 't'"),
                                        ('{"t": 0.0, "pixel": [1]}\n', "field 'pixel'"))):
        bad = tmp_path / f"truth{i}.jsonl"
        bad.write_text(text)
        cases.append((("--twin", TWIN, "--registration", REG, "--truth", bad, "-o", out), (str(bad), "line 1", needle)))
    # -o an existing directory
    cases.append((("--twin", TWIN, "--registration", REG, "-o", tmp_path), ("-o", "is a directory")))
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(lambda c: vistad("replay", video, *c[0]), cases))
    for (_, needles), r in zip(cases, results):
        _one_line_error(r, *needles)
    assert not out.exists()


def test_replay_output_is_strict_json(rendered, tmp_path):
    out = tmp_path / "s.jsonl"
    r = vistad("replay", rendered / "video.avi", "--twin", TWIN, "--registration", REG, "--fps", "30", "-o", out)
    assert r.returncode == 0, r.stderr

    def no_constants(x):
        raise ValueError(f"non-finite constant {x}")

    for line in out.read_text().splitlines():
        json.loads(line, parse_constant=no_constants)
