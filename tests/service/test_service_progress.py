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
