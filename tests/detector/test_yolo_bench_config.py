"""The yolo bench's configuration choice (etc/examples/yolo.toml) is what really runs.

Not a timing test: the example config runs the detector on the daemon's detector thread with a
fixed number of onnxruntime threads that do not spin-wait and a small native-scale crop around a
fresh hint. These tests load that config as ``vistad run -c etc/examples/yolo.toml`` does and read
the settings back from the live onnxruntime session, in this process and, with
``detector_executor = "process"``, inside the worker process the daemon builds.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="the yolo plugin's default backend needs onnxruntime")

from vistad.bus import Bus
from vistad.clock import ManualClock, MonotonicClock
from vistad.config import load_layered
from vistad.loop import detect_process
from vistad.loop.pipeline import make_context
from vistad.plugins.detectors.yolo import YoloDetector
from vistad.protocols import PluginContext, plugin_stats
from vistad.types import SearchHint

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "etc" / "examples" / "yolo.toml"


def _ctx() -> PluginContext:
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None)


@pytest.mark.parametrize("threads, spin", [(1, False), (2, False), (2, True)])
def test_session_runs_with_the_configured_threads_and_spinning(threads, spin):
    det = YoloDetector(YoloDetector.Options(threads=threads, spin=spin, warmup=False), _ctx())
    engine = plugin_stats(det, "detector")["engine"]  # read back from the live session's options
    assert engine == {"backend": "onnxruntime", "threads": threads, "spinning": spin}


def test_spinning_is_off_by_default():
    assert YoloDetector.Options().spin is False


def test_example_config_choice_is_what_the_detector_runs_with():
    cfg = load_layered([EXAMPLE])
    assert (cfg.daemon.detector_executor, cfg.daemon.detector_threads) == ("thread", 1)
    sel = cfg.selection("detector")
    assert sel.name == "yolo"
    assert (sel.options.threads, sel.options.spin, sel.options.crop_px) == (2, False, 160)
    det = sel.create(make_context(cfg, MonotonicClock(), Bus(), lambda f: None, {}))
    assert plugin_stats(det, "detector")["engine"] == {"backend": "onnxruntime", "threads": 2, "spinning": False}


def test_in_its_own_process_the_worker_runs_the_configured_detector():
    # the alternative for a loop that must never share the GIL with perception
    cfg = load_layered([EXAMPLE], ['daemon.detector_executor="process"'])
    assert cfg.daemon.detector_executor == "process"
    sel = cfg.selection("detector")
    ctx = make_context(cfg, MonotonicClock(), Bus(), lambda f: None, {})
    ex = detect_process.make_executor(sel.info.cls, sel.options, ctx)  # what the pipeline builds for "process"
    try:
        info = ex.submit(detect_process.describe).result(timeout=120)
        assert info["pid"] != os.getpid()
        assert info["plugin"] == "yolo" and info["options"] == sel.options
        w, h = ctx.projection.image_size
        img = np.full((int(h), int(w)), 128, np.uint8)  # an empty field: no robot
        hint = SearchHint(float(w) / 2, float(h) / 2, 20.0)
        assert ex.submit(detect_process.detect, img, hint).result(timeout=60) == []
        st = ex.submit(detect_process.stats).result(timeout=60)
        assert st["engine"] == {"backend": "onnxruntime", "threads": 2, "spinning": False}
        assert st["frames"] == 1  # the frame was detected in the worker, not in this process
    finally:
        detect_process.kill_workers(ex)
        ex.shutdown(wait=False, cancel_futures=True)
