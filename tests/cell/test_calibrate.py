"""`vistad cell calibrate`: the rigid fit, outlier rejection, refusals, CELL.json and load_cell."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.cell import load_cell
from vistad.cell.calibrate import calibrate, parse_pairs
from vistad.cli import main
from vistad.errors import InputError

# the bench's T_base_twin (etc/vistad.toml), a plausible cell transform
TRUE_R = Rotation.from_quat([0.707107, 0.0, 0.0, 0.707107], scalar_first=True) * Rotation.from_euler("xyz", [2.0, -3.0, 1.5], degrees=True)
TRUE_T = np.array([546.4, -90.5, 190.358])


def _points(n: int, seed: int) -> np.ndarray:
    """Fiducial-like twin points spread over the phantom (mm)."""
    rng = np.random.default_rng(seed)
    return rng.uniform([-20.0, -40.0, -30.0], [200.0, 40.0, 30.0], size=(n, 3))


def _csv(names, twin, base) -> str:
    rows = ["name,x_twin,y_twin,z_twin,x_base,y_base,z_base"]
    rows += [",".join([n, *(f"{x:.5f}" for x in a), *(f"{x:.5f}" for x in b)]) for n, a, b in zip(names, twin, base)]
    return "\n".join(rows) + "\n"


def _pairs(n=8, seed=0, noise_mm=0.3, outlier=None):
    twin = _points(n, seed)
    rng = np.random.default_rng(1000 + seed)
    base = TRUE_R.apply(twin) + TRUE_T + rng.normal(0.0, noise_mm, size=twin.shape)
    names = [f"F{i + 1}" for i in range(n)]
    if outlier is not None:
        i, d = outlier
        base[i] += d
    return names, twin, base


HELIX_FIDUCIALS = np.array([  # etc/phantoms/helix/fiducials.json (twin mm)
    [0.0, -29.0, -24.0], [60.3, -29.0, 24.0], [120.7, -29.0, -24.0], [181.0, -29.0, 24.0],
    [0.0, 29.0, 24.0], [60.3, 29.0, -24.0], [120.7, 29.0, 24.0], [181.0, 29.0, -24.0]])
LANDMARKS = np.array([[-20.0, -60.0, -60.0], [200.0, -60.0, -60.0], [-20.0, 60.0, 60.0], [200.0, 60.0, 60.0]])


def _errors(twin, noise_per_axis_mm, seeds):
    """Rotation (deg) and worst-point position (mm) errors of the fit, one per noise draw."""
    ang, pos = [], []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        base = TRUE_R.apply(twin) + TRUE_T + rng.normal(0.0, noise_per_axis_mm, size=twin.shape)
        names = [f"P{i}" for i in range(len(twin))]
        cal = calibrate(parse_pairs(_csv(names, twin, base)))
        assert not cal.rejected          # noise alone never looks like an outlier
        ang.append(math.degrees((cal.fit.rotation * TRUE_R.inv()).magnitude()))
        pos.append(float(np.max(np.linalg.norm(cal.fit.apply(twin) - (TRUE_R.apply(twin) + TRUE_T), axis=1))))
    return np.array(ang), np.array(pos)


def test_recovers_known_transform_under_noise():
    """0.3 mm noise: within 0.5 mm and 0.2 deg in 95 % of 100 draws, for the 8 helix fiducials
    at 0.3 mm RMS (3-D) and for the fiducials + 4 landmarks at 0.3 mm per axis. (The 8 fiducials
    alone at 0.3 mm PER AXIS reach p95 0.33 deg: their 181 x 58 x 48 mm spread is too small.)"""
    ang, pos = _errors(HELIX_FIDUCIALS, 0.3 / math.sqrt(3.0), range(100))
    assert np.percentile(ang, 95) < 0.2 and np.percentile(pos, 95) < 0.5, (np.percentile(ang, 95), np.percentile(pos, 95))
    assert np.median(ang) < 0.12 and np.median(pos) < 0.3
    ang, pos = _errors(np.vstack([HELIX_FIDUCIALS, LANDMARKS]), 0.3, range(100, 200))
    assert np.percentile(ang, 95) < 0.2 and np.percentile(pos, 95) < 0.5, (np.percentile(ang, 95), np.percentile(pos, 95))


def test_exact_pairs_give_the_exact_transform():
    names, twin, base = _pairs(noise_mm=0.0)
    cal = calibrate(parse_pairs(_csv(names, twin, base)))
    assert math.degrees((cal.fit.rotation * TRUE_R.inv()).magnitude()) < 1e-4
    assert np.linalg.norm(cal.fit.translation_mm - TRUE_T) < 1e-3 and cal.rms_mm < 1e-4


def test_planted_5mm_outlier_is_rejected_and_named(tmp_path, capsys):
    twin = np.vstack([HELIX_FIDUCIALS, LANDMARKS])
    base = TRUE_R.apply(twin) + TRUE_T + np.random.default_rng(7).normal(0.0, 0.3, size=twin.shape)
    base[4] += [3.0, -4.0, 0.0]                     # F5 touched 5 mm off
    names = [f"F{i + 1}" for i in range(len(twin))]
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv(names, twin, base))
    out = tmp_path / "cell.json"
    assert main(["cell", "calibrate", "--points", str(pts), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "rejected as outliers (> 2 mm): F5" in text
    cell = json.loads(out.read_text())
    assert list(cell["rejected"]) == ["F5"]
    assert 4.0 < cell["rejected"]["F5"] < 6.5
    assert "F5" not in cell["used"] and len(cell["used"]) == 11
    assert cell["residuals_mm"]["F5"] > 4.0           # every point's residual is reported
    loaded = load_cell(out)
    ang_err = math.degrees((loaded.base_from_twin.rotation * TRUE_R.inv()).magnitude())
    assert ang_err < 0.2 and np.linalg.norm(loaded.base_from_twin.position_mm - TRUE_T) < 0.5
    # the kept fit is the fit of the clean points
    clean = calibrate(parse_pairs(_csv(names[:4] + names[5:], np.delete(twin, 4, 0), np.delete(base, 4, 0))))
    assert math.degrees((clean.fit.rotation * loaded.base_from_twin.rotation.inv()).magnitude()) < 1e-5
    assert loaded.rms_mm is not None and loaded.rms_mm < 0.6
    assert set(cell["provenance"]) >= {"tool", "vistad_version", "points_sha256", "created_utc"}


def test_collinear_points_refused(tmp_path, capsys):
    t = np.linspace(0.0, 1.0, 5)[:, None]
    twin = t * np.array([200.0, 10.0, 5.0]) + np.random.default_rng(0).normal(0, 0.05, (5, 3))
    base = TRUE_R.apply(twin) + TRUE_T
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv([f"P{i}" for i in range(5)], twin, base))
    out = tmp_path / "cell.json"
    assert main(["cell", "calibrate", "--points", str(pts), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vistad: error: ") and "collinear" in err[0]
    assert not out.exists()


def test_too_few_points_refused(tmp_path, capsys):
    names, twin, base = _pairs(n=2)
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv(names, twin, base))
    assert main(["cell", "calibrate", "--points", str(pts), "-o", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "2 point(s): expected at least 3" in err


def test_rms_over_limit_refused_and_nothing_written(tmp_path, capsys):
    names, twin, base = _pairs(seed=1, noise_mm=1.5)   # a sloppy touch: RMS ~ 2 mm
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv(names, twin, base))
    out = tmp_path / "cell.json"
    out.write_text("old")
    rc = main(["cell", "calibrate", "--points", str(pts), "-o", str(out), "--max-rms-mm", "1.0", "--outlier-mm", "20"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "exceeds --max-rms-mm 1" in err and "not written" in err
    assert out.read_text() == "old"


@pytest.mark.parametrize("text, needle", [
    ("", "empty"),
    ("name,x,y\nA,1,2\n", "header"),
    ("name,x_twin,y_twin,z_twin,x_base,y_base,z_base\nA,1,2,3,4,5\n", "row 2 has 6 columns"),
    ("name,x_twin,y_twin,z_twin,x_base,y_base,z_base\nA,1,2,x,4,5,6\n", "column 'z_twin' = 'x'"),
    ("name,x_twin,y_twin,z_twin,x_base,y_base,z_base\nA,1,2,nan,4,5,6\n", "finite"),
    ("name,x_twin,y_twin,z_twin,x_base,y_base,z_base\nA,1,2,3,4,5,6\nA,1,2,3,4,5,6\n", "used twice"),
])
def test_bad_csv_is_one_clear_error(text, needle):
    with pytest.raises(InputError, match=needle):
        parse_pairs(text, "pairs.csv")


def test_load_cell_rejects_bad_files(tmp_path):
    p = tmp_path / "cell.json"
    p.write_text('{"base_from_twin": {"position_mm": [1, 2, NaN], "quaternion_wxyz": [1, 0, 0, 0]}}')
    with pytest.raises(InputError, match="strict JSON"):
        load_cell(p)
    p.write_text('{"base_from_twin": {"position_mm": [1, 2, 3], "quaternion_wxyz": [2, 0, 0, 0]}}')
    with pytest.raises(InputError, match="unit"):
        load_cell(p)
    p.write_text('{"base_from_twin": {"position_mm": [1, 2, 3]}}')
    with pytest.raises(InputError, match="quaternion_wxyz' missing"):
        load_cell(p)
    with pytest.raises(InputError, match="not found"):
        load_cell(tmp_path / "none.json")
    p.write_text('{"base_from_twin": {"position_mm": [1, 2, 3], "quaternion_wxyz": [1, 0, 0, 0]}}')
    assert load_cell(p).base_from_twin_table == {"position_mm": [1.0, 2.0, 3.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def test_nearly_collinear_points_refused(tmp_path, capsys):
    """Points 1.3 mm RMS off a line pass a 1 mm collinearity test, but the rotation about that line
    then rests on a 2.6 mm lever: 0.3 mm of touch noise turns it by degrees while the RMS stays
    small. Such a fit must be refused, not written."""
    twin = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [200.0, 0.0, 0.0], [100.0, 3.0, 0.0]])
    errs = []
    for seed in range(20):
        base = TRUE_R.apply(twin) + TRUE_T + np.random.default_rng(seed).normal(0.0, 0.3, twin.shape)
        fit = __import__("vistad.cell.calibrate", fromlist=["fit_rigid"]).fit_rigid(twin, base)
        errs.append(math.degrees((fit.rotation * TRUE_R.inv()).magnitude()))
    assert max(errs) > 3.0                       # the danger is real: degrees of rotation error
    base = TRUE_R.apply(twin) + TRUE_T
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv([f"P{i}" for i in range(4)], twin, base))
    out = tmp_path / "cell.json"
    assert main(["cell", "calibrate", "--points", str(pts), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nearly collinear" in err[0] and "deg" in err[0]
    assert not out.exists()


def test_well_spread_points_still_accepted():
    cal = calibrate(parse_pairs(_csv([f"P{i}" for i in range(8)], HELIX_FIDUCIALS, TRUE_R.apply(HELIX_FIDUCIALS) + TRUE_T)))
    assert cal.rms_mm < 1e-3 and len(cal.used) == 8


@pytest.mark.parametrize("key,value", [("rejected", {"F1": "x"}), ("rejected", {"F1": True}), ("residuals_mm", {"F1": "1e999"}),
                                       ("residuals_mm", {"F1": -1.0}), ("rejected", {"F1": "1e999"})])
def test_load_cell_rejects_bad_residual_maps(tmp_path, key, value):
    """Every value a number: a string was a ValueError traceback, and 1e999 (json reads it as
    inf) went through into the report."""
    good = {"base_from_twin": {"position_mm": [1.0, 2.0, 3.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}}
    text = json.dumps({**good, key: value}).replace('"1e999"', "1e999")
    p = tmp_path / "cell.json"
    p.write_text(text)
    with pytest.raises(InputError, match=rf"key '{key}\.F1'"):
        load_cell(p)


def test_points_that_disagree_as_a_whole_are_refused_not_stripped_to_three(tmp_path, capsys):
    """Every point 2.5..5 mm off (a wrong pointer_tip_mm, the phantom moved between touches):
    leave-one-out used to strip 5 of 8 points and write a 3-point fit with RMS < 1 mm that was
    6.5 mm wrong. Outlier rejection is for a mistouched point or two, not for the majority."""
    twin = np.random.default_rng(0).uniform([-20.0, -40.0, -30.0], [200.0, 40.0, 30.0], (8, 3))
    rng = np.random.default_rng(5)
    d = rng.normal(size=(8, 3))
    d *= rng.uniform(2.5, 5.0, (8, 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    base = TRUE_R.apply(twin) + TRUE_T + d
    pts = tmp_path / "pairs.csv"
    pts.write_text(_csv([f"P{i}" for i in range(8)], twin, base))
    out = tmp_path / "cell.json"
    assert main(["cell", "calibrate", "--points", str(pts), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "disagree" in err[-1] and "pointer_tip_mm" in err[-1]
    assert not out.exists()


def test_an_outlier_among_four_points_is_refused_not_dropped_to_an_unchecked_three(tmp_path, capsys):
    twin = HELIX_FIDUCIALS[[0, 3, 5, 6]]
    base = TRUE_R.apply(twin) + TRUE_T
    base[1] += [0.0, 5.0, 0.0]
    with pytest.raises(InputError, match=r"P1.*touch more points or re-touch"):
        calibrate(parse_pairs(_csv([f"P{i}" for i in range(4)], twin, base)))


def test_two_outliers_among_twelve_are_both_rejected():
    twin = np.vstack([HELIX_FIDUCIALS, LANDMARKS])
    base = TRUE_R.apply(twin) + TRUE_T + np.random.default_rng(3).normal(0.0, 0.2, twin.shape)
    base[2] += [0.0, 0.0, 6.0]
    base[9] += [4.0, 0.0, 0.0]
    cal = calibrate(parse_pairs(_csv([f"P{i}" for i in range(12)], twin, base)))
    assert set(cal.rejected) == {"P2", "P9"} and cal.rms_mm < 0.5
