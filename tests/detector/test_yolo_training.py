"""Offline Ultralytics environment, the torchvision NMS shim and a tiny real training run.

The training tests need the ``train`` extra (torch, torchvision, ultralytics, onnx, onnxslim) and
are skipped with a reason when it is absent.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vistad.detector import offline
from vistad.errors import InputError

REPO = Path(__file__).resolve().parents[2]


def test_configure_environment(tmp_path, monkeypatch):
    for k in ("YOLO_OFFLINE", "YOLO_AUTOINSTALL", "YOLO_CONFIG_DIR", "MPLCONFIGDIR"):
        monkeypatch.delenv(k, raising=False)
    d = offline.configure_environment(tmp_path / "cfg", verbose=False)
    assert d == (tmp_path / "cfg").resolve()
    assert os.environ["YOLO_OFFLINE"] == "1" and os.environ["YOLO_AUTOINSTALL"] == "0"
    assert os.environ["YOLO_CONFIG_DIR"] == str(d) and os.environ["YOLO_VERBOSE"] == "False"
    if __import__("importlib").util.find_spec("matplotlib") is not None:
        font = d / "Ultralytics" / "Arial.ttf"
        assert font.is_file() and font.read_bytes()[:4] in (b"\x00\x01\x00\x00", b"true", b"OTTO")


def test_default_config_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("VISTAD_YOLO_CONFIG_DIR", str(tmp_path / "x"))
    assert offline.default_config_dir() == (tmp_path / "x").resolve()
    monkeypatch.delenv("VISTAD_YOLO_CONFIG_DIR")
    monkeypatch.chdir(tmp_path)
    assert offline.default_config_dir() == (tmp_path / ".yolo").resolve()


def test_greedy_nms_matches_torchvision():
    torch = pytest.importorskip("torch", reason="the NMS shim is torch code")
    tv_ops = pytest.importorskip("torchvision.ops", reason="compared against torchvision's own NMS")
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 100, (200, 2))
    wh = rng.uniform(5, 30, (200, 2))
    boxes = torch.tensor(np.hstack([xy, xy + wh]), dtype=torch.float32)
    scores = torch.tensor(rng.uniform(0, 1, 200), dtype=torch.float32)
    for thr in (0.3, 0.5, 0.7):
        ours = offline.greedy_nms(boxes, scores, thr)
        ref = tv_ops.nms(boxes, scores, thr)
        assert torch.equal(ours, ref)
    assert offline.greedy_nms(boxes[:0], scores[:0], 0.5).numel() == 0


def test_shim_is_a_noop_on_a_working_torchvision():
    pytest.importorskip("torchvision", reason="needs the train extra")
    code = "from vistad.detector.offline import install_torchvision_shim as s; r = s(); import torchvision.ops as o, torch; print(r, o.nms(torch.tensor([[0.,0,1,1]]), torch.tensor([1.]), 0.5).tolist())"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-2:] == ["native", "[0]"] or r.stdout.strip().endswith("shim [0]")


def test_train_rejects_bad_arguments(tmp_path):
    from vistad.detector.train import TrainSpec, train_detector

    with pytest.raises(InputError, match="data.yaml"):
        train_detector(tmp_path / "nope", tmp_path / "m.onnx", TrainSpec(epochs=1, imgsz=64))
    (tmp_path / "data.yaml").write_text("path: x\ntrain: a\nval: b\n")
    with pytest.raises(InputError, match=".onnx or .pt"):
        train_detector(tmp_path, tmp_path / "m.bin", TrainSpec(epochs=1, imgsz=64))
    with pytest.raises(InputError, match="multiple of 32"):
        train_detector(tmp_path, tmp_path / "m.onnx", TrainSpec(epochs=1, imgsz=50))


# A process that records every network attempt, then runs the CLI handlers: dataset + train.
_GUARD = r"""
import json, socket, sys
attempts = []
_orig_gai = socket.getaddrinfo
def gai(host, *a, **k):
    if host not in ("localhost", "127.0.0.1", "::1", None):
        attempts.append(("getaddrinfo", str(host)))
        raise OSError("network disabled in this test")
    return _orig_gai(host, *a, **k)
socket.getaddrinfo = gai
_orig_connect = socket.socket.connect
def connect(self, addr):
    if not (isinstance(addr, str) or (isinstance(addr, tuple) and addr[0] in ("127.0.0.1", "::1", "localhost"))):
        attempts.append(("connect", str(addr)))
        raise OSError("network disabled in this test")
    return _orig_connect(self, addr)
socket.socket.connect = connect
import argparse
from vistad.detector import commands
ap = argparse.ArgumentParser(); commands.register(ap.add_subparsers())
out = sys.argv[1]
for argv in (["detector", "dataset", "--out", out + "/ds", "--images", "8", "--seed", "1", "--crop-min", "64", "--crop-max", "256"],
             ["detector", "train", out + "/ds", "--epochs", "1", "--imgsz", "64", "--batch", "4", "-o", out + "/m.onnx", "--quiet"]):
    a = ap.parse_args(argv)
    assert a.func(a) == 0
print("ATTEMPTS", json.dumps(attempts))
"""


@pytest.mark.slow
def test_tiny_training_run_offline(tmp_path):
    pytest.importorskip("torch", reason="training needs the train extra (torch)")
    pytest.importorskip("ultralytics", reason="training needs the train extra (ultralytics)")
    pytest.importorskip("onnx", reason="ONNX export needs onnx")
    pytest.importorskip("onnxslim", reason="ONNX export needs onnxslim")
    pytest.importorskip("onnxruntime", reason="the exported model is checked with onnxruntime")
    env = dict(os.environ, VISTAD_YOLO_CONFIG_DIR=str(tmp_path / "cfg"), PYTHONPATH=str(REPO))
    env.pop("YOLO_CONFIG_DIR", None)
    r = subprocess.run([sys.executable, "-c", _GUARD, str(tmp_path)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("ATTEMPTS ")][-1]
    assert json.loads(line[len("ATTEMPTS "):]) == []  # no network attempt at all
    for suffix in (".pt", ".onnx", ".json"):
        assert (tmp_path / f"m{suffix}").is_file()
    rec = json.loads((tmp_path / "m.json").read_text())
    assert rec["epochs_completed"] == 1 and rec["train"]["imgsz"] == 64 and rec["train"]["threads"] == 2
    assert rec["dataset"]["spec"]["seed"] == 1 and rec["dataset"]["counts"]["train"] + rec["dataset"]["counts"]["val"] == 8
    assert rec["command"][:3] == ["vistad", "detector", "train"]
    assert 200_000 < rec["parameters"] < 2_000_000
    settings = json.loads((tmp_path / "cfg" / "Ultralytics" / "settings.json").read_text())
    assert settings["sync"] is False and settings["mlflow"] is False and settings["wandb"] is False
    assert (tmp_path / "cfg" / "Ultralytics" / "Arial.ttf").is_file()
    # the exported model loads in the daemon plugin and returns well-formed candidates
    from vistad.bus import Bus
    from vistad.clock import ManualClock
    from vistad.plugins.detectors.yolo import YoloDetector
    from vistad.protocols import PluginContext

    d = YoloDetector(YoloDetector.Options(model=str(tmp_path / "m.onnx"), conf=0.0), PluginContext(clock=ManualClock(), bus=Bus(), report_fault=print))
    out = d.detect(np.full((128, 128), 120, np.uint8), None)
    assert len(out) <= d.options.max_candidates
    assert all(0.0 <= c.confidence <= 1.0 for c in out)
