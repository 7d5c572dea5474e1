"""Registration from fiducials: accuracy on held-out points, affine fits, bad files, the command."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.sim.carm import default_carm_for, default_fiducials_mm
from vistad.sim.phantoms import get_phantom
from vistad.twin.projection import AffineProjection, load_registration
from vistad.twin.register_cmd import register_command
from vistad.twin.registration import (
    fiducials_from_json,
    fiducials_json,
    fit_affine,
    load_fiducials,
    register_fiducials,
)

PITCH = 0.28


def noisy_fiducials(phantom_name: str, seed: int, sigma_px: float = 0.5):
    ph = get_phantom(phantom_name)
    P = default_carm_for(ph)
    X = default_fiducials_mm(ph)
    rng = np.random.default_rng(seed)
    U = P.project(X) + rng.normal(0.0, sigma_px, (len(X), 2))
    raw = fiducials_json([f"F{i}" for i in range(len(X))], X, U, P.image_size, 1000.0, PITCH)
    return ph, P, raw


@pytest.mark.parametrize("name", ["helix", "loop", "sinusoid"])
def test_perspective_recovers_projection_on_held_out_points(name):
    worst = 0.0
    for seed in range(10):
        ph, P, raw = noisy_fiducials(name, seed)
        reg = register_fiducials(fiducials_from_json(raw))
        held_out = ph.sample(1.0)  # the vessel itself: no fiducial lies on it
        err = np.linalg.norm(reg.projection.project(held_out) - P.project(held_out), axis=1)
        worst = max(worst, float(np.sqrt(np.mean(err**2))))
        assert reg.n_fiducials == 8
        assert 0.2 < reg.rms_px < 1.0  # 0.5 px noise per axis, 6 of 16 dof absorbed by the pose
        assert reg.rms_mm == pytest.approx(reg.rms_px * 0.2, rel=0.05)
        assert np.allclose(reg.projection.R @ reg.projection.R.T, np.eye(3), atol=1e-9)
    assert worst < 1.0


def test_predicted_error_tracks_actual_error():
    ph, P, raw = noisy_fiducials("helix", 3)
    reg = register_fiducials(fiducials_from_json(raw))
    pts = ph.sample(2.0)
    pred = reg.predicted_error_px(pts)
    assert pred.shape == (len(pts),)
    assert np.all(pred > 0.05) and np.all(pred < 1.5)


def test_exact_fiducials_give_exact_pose():
    ph, P, raw = noisy_fiducials("helix", 0, sigma_px=0.0)
    reg = register_fiducials(fiducials_from_json(raw))
    assert reg.rms_px < 1e-3
    assert np.allclose(reg.projection.R, P.R, atol=1e-6)
    assert np.allclose(reg.projection.t, P.t, atol=1e-3)


def test_affine_fit_recovers_an_affine_camera():
    rng = np.random.default_rng(5)
    A = np.array([[4.9, 0.3, 0.1, 512.0], [-0.2, -5.1, 0.4, 500.0]])
    X = rng.uniform(-60, 60, (10, 3))
    true = AffineProjection(A=A, image_size=(1024, 1024))
    U = true.project(X) + rng.normal(0, 0.5, (10, 2))
    reg = fit_affine(X, U, (1024, 1024))
    held = rng.uniform(-50, 50, (200, 3))
    err = np.linalg.norm(reg.projection.project(held) - true.project(held), axis=1)
    assert np.sqrt(np.mean(err**2)) < 1.0
    assert reg.rms_mm == pytest.approx(reg.rms_px * true.mm_per_px(), rel=0.02)
    assert reg.predicted_error_px(held) is not None


def test_affine_coplanar_assumes_beam_along_normal():
    rng = np.random.default_rng(6)
    X = np.column_stack([rng.uniform(-50, 50, (8, 2)), np.full(8, 3.0)])
    A = np.array([[5.0, 0.0, 0.0, 512.0], [0.0, -5.0, 0.0, 512.0]])
    true = AffineProjection(A=A, image_size=(1024, 1024))
    reg = fit_affine(X, true.project(X), (1024, 1024))
    assert "coplanar" in reg.note
    assert np.allclose(reg.projection.A, A, atol=1e-6)


def _raw(n=6, **over):
    ph, P, raw = noisy_fiducials("helix", 1)
    raw["points"] = raw["points"][:n]
    raw.update(over)
    return raw


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda r: r.update(points=r["points"][:3]), "at least 4"),
        (lambda r: r["points"][2].update(twin_mm=[1.0, float("nan"), 2.0]), "NaN"),
        (lambda r: r["points"][1].update(twin_mm=r["points"][0]["twin_mm"]), "same twin_mm"),
        (lambda r: r["points"][1].update(image_px=r["points"][0]["image_px"]), "same image_px"),
        (lambda r: [p.update(twin_mm=[10.0 * i, 2.0 * i, 0.0]) for i, p in enumerate(r["points"])], "collinear"),
        (lambda r: r["points"][0].update(image_px=[1500.0, 10.0]), "outside image_size"),
        (lambda r: r.update(image_size=[1024]), "image_size"),
        (lambda r: r.update(model="fisheye"), "model"),
        (lambda r: r["points"][0].update(twin_mm=[1.0, 2.0]), "3 numbers"),
        (lambda r: r.update(sid_mm=-5), "sid_mm"),
        (lambda r: r["points"][3].update(name=r["points"][0]["name"]), "used twice"),
    ],
)
def test_bad_fiducials_are_clear_input_errors(tmp_path, mutate, message):
    raw = _raw()
    mutate(raw)
    path = tmp_path / "f.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(InputError, match=message) as e:
        register_fiducials(load_fiducials(path))
    assert str(path) in str(e.value)


def test_perspective_needs_the_carm_geometry():
    raw = _raw()
    del raw["sid_mm"]
    with pytest.raises(InputError, match="sid_mm"):
        register_fiducials(fiducials_from_json(raw))
    assert register_fiducials(fiducials_from_json(raw), "affine").projection.model == "affine"


def test_scrambled_correspondences_do_not_yield_a_silent_good_fit():
    ph, P, raw = noisy_fiducials("helix", 2)
    pts = raw["points"]
    uv = [p["image_px"] for p in pts]
    for p, u in zip(pts, uv[3:] + uv[:3]):
        p["image_px"] = u
    try:
        reg = register_fiducials(fiducials_from_json(raw))
    except InputError:
        return
    assert reg.rms_px > 20.0


def test_register_command_writes_registration(tmp_path, twin_file, capsys):
    ph, P, raw = noisy_fiducials("helix", 4)
    fpath = tmp_path / "fid.json"
    fpath.write_text(json.dumps(raw))
    out = tmp_path / "reg" / "REG.json"
    args = argparse.Namespace(twin=str(twin_file("helix")), fiducials=str(fpath), output=str(out), model=None)
    assert register_command(args) == 0
    proj = load_registration(out)
    saved = json.loads(out.read_text())
    assert saved["n_fiducials"] == 8 and saved["rms_px"] < 1.0 and saved["rms_mm"] < 0.2
    assert saved["provenance"]["fiducials_sha256"] and saved["twin_check"]["inside_image_fraction"] == 1.0
    pts = ph.sample(1.0)
    assert np.sqrt(np.mean(np.sum((proj.project(pts) - P.project(pts)) ** 2, axis=1))) < 1.0
    printed = capsys.readouterr().out
    assert "px" in printed and "mm" in printed
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp file left


def test_register_command_rejects_a_twin_outside_the_image(tmp_path, twin_file):
    ph, P, raw = noisy_fiducials("helix", 4)
    for p in raw["points"]:
        # fiducials measured in another frame, 5 m from the twin's: the fit cannot see the twin
        p["twin_mm"] = [x + 5000.0 for x in p["twin_mm"]]
    fpath = tmp_path / "fid.json"
    fpath.write_text(json.dumps(raw))
    args = argparse.Namespace(twin=str(twin_file("helix")), fiducials=str(fpath), output=str(tmp_path / "r.json"), model=None)
    with pytest.raises(InputError, match="inside"):
        register_command(args)
    assert not (tmp_path / "r.json").exists()


def test_register_command_missing_twin(tmp_path):
    args = argparse.Namespace(twin=str(tmp_path / "none.json"), fiducials="x", output=str(tmp_path / "r.json"), model=None)
    with pytest.raises(InputError, match="not found"):
        register_command(args)


def test_registration_that_puts_the_twin_behind_the_source_names_the_file(tmp_path):
    from vistad.twin.model import Twin
    from vistad.twin.projection import check_in_front

    root = __import__("pathlib").Path(__file__).resolve().parents[2] / "etc" / "phantoms" / "helix"
    twin = Twin.load(root / "twin.json")
    reg = json.loads((root / "registration.json").read_text())
    assert load_registration(root / "registration.json", twin=twin).model == "perspective"
    flip = np.diag([-1.0, 1.0, -1.0])  # the source turned around: a rotation, the twin now behind it
    reg["R"] = (flip @ np.asarray(reg["R"])).tolist()
    reg["t"] = (flip @ np.asarray(reg["t"])).tolist()
    bad = tmp_path / "reg.json"
    bad.write_text(json.dumps(reg))
    load_registration(bad)  # valid on its own
    with pytest.raises(InputError, match=r"reg\.json: the registration puts \d+ of \d+ points of the twin's centerline behind the X-ray source"):
        load_registration(bad, twin=twin)
    check_in_front(AffineProjection(A=np.eye(2, 4), image_size=(10, 10)), twin.centerline_mm, "x")  # affine: no source, no check
