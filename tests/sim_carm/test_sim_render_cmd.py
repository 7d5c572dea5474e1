"""`vistad sim render` / `vistad sim phantom`: files written atomically, truth, fiducials, errors."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest
import trimesh

from vistad.errors import InputError
from vistad.sim import render_cmd
from vistad.sim.carm import CArmRenderer, default_carm_for
from vistad.sim.phantoms import get_phantom
from vistad.twin.projection import load_registration
from vistad.twin.registration import load_fiducials, register_fiducials


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="vistad sim")
    render_cmd.register(parser.add_subparsers(dest="cmd", required=True))
    return parser.parse_args(list(argv))


def run(*argv: str) -> int:
    args = parse(*argv)
    return args.func(args)


def test_render_writes_video_truth_and_fiducials(tmp_path, twin_file, capsys):
    twin = twin_file("straight")
    P = default_carm_for(get_phantom("straight"))
    reg = tmp_path / "REG.json"
    reg.write_text(json.dumps(P.to_json()))
    out = tmp_path / "run"
    assert run("render", str(twin), "--registration", str(reg), "--trajectory", "forward-back", "-o", str(out),
               "--frames", "24", "--drop", "0.25", "--seed", "3", "--png", "--fiducials", "--distractor") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["fiducials.json", "frames", "summary.json", "true_registration.json", "truth.jsonl", "video.avi"]
    lines = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines] == list(range(24))
    delivered = [x for x in lines if not x["dropped"]]
    assert 0 < len(delivered) < 24
    assert [x["video_frame"] for x in delivered] == list(range(len(delivered)))
    assert all(x["video_frame"] is None for x in lines if x["dropped"])
    for x in lines:
        assert set(x) >= {"frame", "t", "s_mm", "position_mm", "pixel", "visible", "dropped"}
        assert x["t"] == pytest.approx(x["frame"] / 15.0, abs=1e-6)
    cap = cv2.VideoCapture(str(out / "video.avi"))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        n += 1
        assert img.shape[:2] == (1024, 1024)
    assert n == len(delivered)
    pngs = sorted(p.name for p in (out / "frames").iterdir())
    assert pngs == [f"{x['frame']:06d}.png" for x in delivered]
    png = cv2.imread(str(out / "frames" / pngs[-1]), cv2.IMREAD_GRAYSCALE)
    u, v = (int(round(c)) for c in delivered[-1]["pixel"])
    assert png[v, u] < 0.75 * np.median(png[v - 40 : v + 40, u - 40 : u + 40])   # the robot is there
    fid = load_fiducials(out / "fiducials.json")
    fit = register_fiducials(fid)
    pts = get_phantom("straight").sample(1.0)
    assert np.sqrt(np.mean(np.sum((fit.projection.project(pts) - P.project(pts)) ** 2, axis=1))) < 1.0
    assert 0.2 < fit.rms_px < 1.0                                             # the 0.5 px noise is there
    assert np.allclose(load_registration(out / "true_registration.json").K, P.K)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_fired"] == 24 and summary["frames_dropped"] == 24 - len(delivered)
    assert summary["dose_mgy"] == pytest.approx(24 * 0.78e-3)
    printed = capsys.readouterr().out
    assert "registration vs true C-arm" in printed and "RMS 0.00 px" in printed


def test_render_png_frames_match_the_renderer(tmp_path, twin_file):
    out = tmp_path / "run"
    run("render", str(twin_file("arc")), "-o", str(out), "--frames", "3", "--png", "--seed", "1")
    ph = get_phantom("arc")
    line = json.loads((out / "truth.jsonl").read_text().splitlines()[2])
    img = cv2.imread(str(out / "frames" / "000002.png"), cv2.IMREAD_GRAYSCALE)
    from vistad.sim.carm import RenderOptions

    r = CArmRenderer(default_carm_for(ph), ph, RenderOptions(seed=1))
    again, _ = r.render(line["s_mm"], line["t"], np.random.default_rng(np.random.SeedSequence([1, 2])))
    assert np.array_equal(img, again)


def test_render_infers_the_phantom_and_rejects_a_mismatch(tmp_path, twin_file):
    twin = twin_file("sinusoid")
    out = tmp_path / "a"
    run("render", str(twin), "-o", str(out), "--frames", "2")
    assert json.loads((out / "summary.json").read_text())["phantom"] == "sinusoid"
    with pytest.raises(InputError, match="does not match phantom 'helix'"):
        run("render", str(twin), "--phantom", "helix", "-o", str(tmp_path / "b"), "--frames", "2")


def test_render_bad_inputs_are_input_errors(tmp_path, twin_file):
    with pytest.raises(InputError, match="twin file not found"):
        run("render", str(tmp_path / "missing.json"), "-o", str(tmp_path / "o"))
    twin = twin_file("straight")
    args = parse("render", str(twin), "-o", str(tmp_path / "o"))
    args.phantom = "nope"  # argparse's choices stop this on the command line; the handler too
    with pytest.raises(InputError, match="unknown phantom 'nope'"):
        args.func(args)
    reg = tmp_path / "REG.json"
    reg.write_text(json.dumps(default_carm_for(get_phantom("straight"), (512, 512)).to_json()))
    with pytest.raises(InputError, match="image_size"):
        run("render", str(twin), "--registration", str(reg), "-o", str(tmp_path / "o"))
    with pytest.raises(InputError, match="--drop"):
        run("render", str(twin), "--drop", "1.5", "-o", str(tmp_path / "o"))
    assert not (tmp_path / "o" / "video.avi").exists()


def test_render_failure_leaves_no_partial_files(tmp_path, twin_file, monkeypatch):
    twin = twin_file("straight")
    out = tmp_path / "run"
    run("render", str(twin), "-o", str(out), "--frames", "4")
    before = (out / "truth.jsonl").read_text()
    calls = {"n": 0}
    real = CArmRenderer.render

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 5:
            raise RuntimeError("disk on fire")
        return real(self, *a, **k)

    monkeypatch.setattr(CArmRenderer, "render", failing)
    with pytest.raises(RuntimeError):
        run("render", str(twin), "-o", str(out), "--frames", "10", "--png")
    assert (out / "truth.jsonl").read_text() == before        # the old complete file, not a half one
    assert not (out / "frames").exists()
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]


def test_phantom_command_writes_a_watertight_mesh(tmp_path, capsys):
    out = tmp_path / "m" / "helix.stl"
    assert run("phantom", "helix", "-o", str(out)) == 0
    mesh = trimesh.load(out)
    assert mesh.is_watertight
    ph = get_phantom("helix")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ph.sample(0.05)).query(mesh.vertices)
    assert d.max() < 1.06 and np.median(d) == pytest.approx(1.05, abs=0.01)   # a 2.1 mm lumen
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    assert "watertight=True" in capsys.readouterr().out
    with pytest.raises(InputError, match="not supported"):
        run("phantom", "helix", "-o", str(tmp_path / "x.vtk"))
    with pytest.raises(InputError, match="unknown phantom 'nope'; choices: arc, flow, helix"):
        run("phantom", "nope", "-o", str(tmp_path / "x.stl"))
    assert not (tmp_path / "x.stl").exists()
