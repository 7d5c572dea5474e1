"""``vistad check-config`` refuses exactly the imaging configs ``vistad run`` refuses (one
check, :func:`vistad.checks.check_imaging`, called by both), and each refusal says where the
offending key came from: the file, ``--set``, the default (rev15 items 6, 7, 13)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.bench.test_closed_loop import REPO, free_udp_ports
from vistad.checks import build_plugins
from vistad.cli import main
from vistad.config import load_layered
from vistad.errors import ConfigError
from vistad.loop.daemon import Daemon, InlineExecutor

SINUSOID = REPO / "etc/examples/sinusoid.toml"
ADAPTIVE = ["--set", "imaging.use=adaptive"]


def _check_config(capsys, *args: str) -> tuple[int, str]:
    rc = main(["check-config", "-c", str(SINUSOID), *args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, (err[-1] if err else "")


def _frames(tmp_path: Path) -> Path:
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k:03d}.png"), np.full((1024, 1024), 128, np.uint8))
    return tmp_path


@pytest.mark.parametrize("case,sets,expected", [
    ("milestone", ["--set", "localizer.use=milestone"],
     r'\[imaging\] use = "adaptive" \(from --set\) needs a localizer that predicts \(kalman\); \[localizer\] use = "milestone" \(from --set\) does not'),
    ("floor", ["--set", "localizer.use=kalman", "--set", "imaging.adaptive.floor_hz=0.5"],
     r"\[imaging.adaptive\] floor_hz = 0.5 \(from --set\) leaves up to 2.00 s between pulses.*navigation.max_stale_s = 1 s "
     rf"\(from {SINUSOID}\).*raise floor_hz to at least 2 Hz"),
    ("idle", ["--set", "localizer.use=kalman", "--set", "imaging.adaptive.idle_hz=0.3"],
     r"\[imaging.adaptive\] idle_hz = 0.3 \(from --set\) leaves up to 3.33 s between pulses.*raise idle_hz to at least 2 Hz"),
    ("idle0", ["--set", "localizer.use=kalman", "--set", "imaging.adaptive.idle_hz=0"],
     r"--set: \[imaging.adaptive\] idle_hz = 0.0: must be >= 0.2"),
])
def test_check_config_refuses_what_run_refuses(capsys, case, sets, expected):
    rc, line = _check_config(capsys, *ADAPTIVE, *sets)
    assert rc == 2 and line.startswith("vistad: error: "), line
    assert re.search(expected, line), line


def test_check_config_refuses_adaptive_on_a_video_source(capsys, tmp_path):
    rc, line = _check_config(capsys, *ADAPTIVE, "--set", "localizer.use=kalman", "--set", "source.use=video",
                             "--set", f"source.video.path={str(_frames(tmp_path))!r}")
    assert rc == 2, line
    assert 'needs a source that accepts pulse requests' in line and '[source] use = "video" (from --set) does not' in line, line


def test_a_key_set_in_a_file_is_blamed_on_that_file(capsys, tmp_path):
    layer = tmp_path / "adaptive.toml"
    layer.write_text('[imaging]\nuse = "adaptive"\n[localizer]\nuse = "milestone"\n')
    rc = main(["check-config", "-c", str(SINUSOID), "-c", str(layer)])
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and f'[imaging] use = "adaptive" (from {layer})' in line and f'"milestone" (from {layer}) does not' in line, line


@pytest.mark.looptime
async def test_run_refuses_with_the_same_line_as_check_config(tmp_path):
    """The pipeline's binding and check-config call the same check: the same words, the same
    origins (before, run named the last -c file for a key given with --set)."""
    client, controller = free_udp_ports(2)
    sets = ["imaging.use=adaptive", "localizer.use=kalman", "imaging.adaptive.idle_hz=0.5",
            f"output.fri.local_port={client}", f"output.fri.controller_port={controller}",
            f"output.sim_robot.bind_port={controller}", f"output.sim_robot.client_port={client}",
            f"output.recording.path={str(tmp_path / 'rec.jsonl')!r}", "daemon.loop='asyncio'", "source.sim.render_thread=false"]
    with pytest.raises(ConfigError) as built:
        build_plugins(load_layered([SINUSOID], sets))
    with pytest.raises(ConfigError) as ran:
        await Daemon(load_layered([SINUSOID], sets), executor=InlineExecutor()).serve()
    assert str(ran.value) == str(built.value)
    assert "idle_hz = 0.5 (from --set)" in str(ran.value) and f"max_stale_s = 1 s (from {SINUSOID})" in str(ran.value)


def test_a_valid_adaptive_config_passes_check_config(capsys):
    rc = main(["check-config", "--no-build", "-c", str(SINUSOID), *ADAPTIVE, "--set", "localizer.use=kalman"])
    assert rc == 0
    cfg = load_layered([SINUSOID], ["imaging.use=adaptive", "localizer.use=kalman"])
    built = build_plugins(cfg)
    assert "imaging.adaptive" in built.plugins
