"""The video and capture sources on real files: pacing, corrupt images, reconnect with backoff."""

from __future__ import annotations

import asyncio
import io
import json

import cv2
import numpy as np
import pytest
import structlog

from vistad import logging as vlog
from vistad.bus import Bus
from vistad.clock import LoopClock
from vistad.errors import InputError
from vistad.plugins.sources.capture import CaptureSource
from vistad.plugins.sources.video import VideoSource
from vistad.protocols import PluginContext


def ctx(tmp_path, faults=None):
    return PluginContext(clock=LoopClock(), bus=Bus(), report_fault=(faults.append if faults is not None else (lambda f: None)), config_path=tmp_path / "c.toml")


def write_video(path, n=12, size=(64, 48), fps=15.0):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size, isColor=False)
    assert w.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0]), 200, np.uint8)
        img[20:28, 4 + 4 * i : 12 + 4 * i] = 10
        w.write(img)
    w.release()


@pytest.mark.looptime
async def test_image_folder_skips_corrupt_images_and_paces_in_realtime(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((32, 40), 50 * i, np.uint8))
    (folder / "002.png").write_bytes(b"not a png")
    src = VideoSource(VideoSource.Options(path="frames", fps=10.0, pace="realtime"), ctx(tmp_path))
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    frames = [f async for f in src.frames()]
    await src.close()
    assert [f.truth["video_index"] for f in frames] == [0, 1, 3, 4]
    assert src.corrupt == 1
    assert all(f.image.shape == (32, 40) and f.image.dtype == np.uint8 for f in frames)
    # realtime: 10 fps on the injected clock
    assert [round(f.t_acquired - t0, 3) for f in frames] == [0.0, 0.1, 0.2, 0.3]


async def test_video_file_fast_pace_and_bad_paths(tmp_path):
    write_video(tmp_path / "v.avi", n=12)
    src = VideoSource(VideoSource.Options(path="v.avi", pace="fast"), ctx(tmp_path))
    assert src.fps == pytest.approx(15.0)
    frames = [f async for f in src.frames()]
    await src.close()
    assert len(frames) == 12 and frames[0].image.ndim == 2
    with pytest.raises(InputError, match="not found"):
        VideoSource(VideoSource.Options(path="missing.avi"), ctx(tmp_path))
    (tmp_path / "junk.avi").write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="cannot open as a video"):
        VideoSource(VideoSource.Options(path="junk.avi"), ctx(tmp_path))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no images"):
        VideoSource(VideoSource.Options(path="empty"), ctx(tmp_path))


@pytest.mark.looptime
async def test_capture_reconnects_with_backoff_and_reports_disconnect(tmp_path):
    faults = []
    missing = tmp_path / "later.avi"
    src = CaptureSource(CaptureSource.Options(device=str(missing), backoff_initial_s=0.5, backoff_max_s=2.0), ctx(tmp_path, faults))
    got = []

    async def consume():
        async for f in src.frames():
            got.append(f)
            if len(got) == 15:
                return

    task = asyncio.ensure_future(consume())
    await asyncio.sleep(3.0)  # device absent: retries at 0.5, 1, 2 s backoff
    assert got == [] and src.status == "disconnected"
    assert any("disconnected" in f.reason for f in faults)
    write_video(missing, n=10)  # the device appears; 10 frames, then it "goes away" (end of file)
    await asyncio.wait_for(task, 60.0)
    await src.close()
    assert src.reconnects >= 2  # opened, lost at the end of the file, reopened
    assert [f.seq for f in got] == list(range(15))


def test_json_logging_when_not_a_tty():
    buf = io.StringIO()
    vlog.configure("info", "auto", stream=buf)
    vlog.bind_session("abc123")
    structlog.get_logger("t").info("milestone_changed", milestone=3)
    structlog.get_logger("t").debug("frame", seq=1)
    structlog.contextvars.clear_contextvars()
    lines = [json.loads(l) for l in buf.getvalue().splitlines()]
    assert len(lines) == 1
    assert lines[0]["event"] == "milestone_changed" and lines[0]["session"] == "abc123" and lines[0]["level"] == "info"
