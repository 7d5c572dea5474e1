"""Progress bars and stage spinners: on a terminal only; nothing (no \\r) in logs and pipes."""

from __future__ import annotations

import io

from vistad.progress import on_tty, progress_bar, stage


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_nothing_is_written():
    out = io.StringIO()
    with progress_bar(10, "sim render", unit="frames", stream=out) as bar:
        for _ in range(10):
            bar.advance()
    with stage("twin build", stream=out):
        pass
    assert out.getvalue() == "" and not on_tty(out)


def test_on_a_terminal_the_bar_shows_count_and_eta():
    out = Tty()
    with progress_bar(50, "replay", unit="frames", stream=out, force=True) as bar:
        for _ in range(20):
            bar.advance()
        bar.update(25)
    text = out.getvalue()
    assert "replay" in text and "/50" in text and "eta" in text


def test_stage_spinner_names_the_step():
    out = Tty()
    with stage("twin build: centerline of lumen.stl", stream=out, force=True):
        pass
    assert "twin build: centerline of lumen.stl" in out.getvalue()


def _frames(folder, n=6):
    import cv2
    import numpy as np

    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(n):
        cv2.imwrite(str(folder / f"f{k:03d}.png"), rng.integers(90, 200, (1024, 1024), dtype=np.uint8))
    return folder


def test_replay_shows_a_bar_with_total_and_eta_on_a_terminal_and_nothing_off_it(tmp_path, capsys):
    from pathlib import Path

    from vistad.replay import replay

    repo = Path(__file__).resolve().parents[2]
    twin, reg = repo / "etc/phantoms/helix/twin.json", repo / "etc/phantoms/helix/registration.json"
    frames = _frames(tmp_path / "frames")
    res = replay(frames, twin, reg, progress=True)
    err = capsys.readouterr().err
    assert len(res.lines) == 6 and "replay" in err and "/6" in err and "eta" in err
    replay(frames, twin, reg, progress=False)
    err = capsys.readouterr().err
    assert "\r" not in err and "/6" not in err


def test_detector_dataset_writes_no_carriage_returns_into_a_log(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "vistad.cli", "detector", "dataset", "--out", str(tmp_path / "ds"), "--images", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "\r" not in r.stdout and (tmp_path / "ds" / "data.yaml").is_file()
