"""twin show: the picture's panels, the projected view, atomic writing."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin.build import twin_from_points
from vistad.twin.projection import AffineProjection
from vistad.twin.show import LINE, MILESTONE, render_twin, show_twin, write_image_atomic


@pytest.fixture(scope="module")
def twin():
    return twin_from_points(get_phantom("arc").sample(0.5), spacing_mm=8.0)


def _has_colour(img, colour, tol=30):
    return int((np.abs(img.astype(int) - np.array(colour)).max(axis=2) < tol).sum())


def test_three_views_and_summary(twin):
    img = render_twin(twin, panel_px=400)
    assert img.shape == (800, 800, 3) and img.dtype == np.uint8
    panels = [img[:400, :400], img[:400, 400:], img[400:, :400], img[400:, 400:]]
    for p in panels[:3]:
        assert _has_colour(p, MILESTONE) > 20
    # top and front views of the planar arc: x-y shows the curve, x-z a straight line
    assert _has_colour(panels[0], LINE) > 300
    line_rows = np.nonzero((np.abs(panels[1].astype(int) - np.array(LINE)).max(axis=2) < 30).any(axis=1))[0]
    assert 0 < np.ptp(line_rows) <= 8
    assert _has_colour(panels[3], LINE) == 0  # no registration: text only


def test_projected_view_puts_milestones_where_the_projection_says(twin):
    A = np.array([[4.0, 0.0, 0.0, 100.0], [0.0, 4.0, 0.0, 60.0]])
    proj = AffineProjection(A=A, image_size=(400, 400))
    img = render_twin(twin, proj, panel_px=400)
    panel = img[400:, 400:]
    assert _has_colour(panel, LINE) > 200
    # reproduce the panel's mapping for the milestone halfway along
    scale = min((400 - 40) / 400, (400 - 60) / 400)
    off = np.array([(400 - 400 * scale) / 2.0, 30 + (400 - 30 - 400 * scale) / 2.0])
    u, v = proj.project(twin.milestones_mm[3]) * scale + off
    patch = panel[int(v) - 3 : int(v) + 4, int(u) - 3 : int(u) + 4]
    assert _has_colour(patch, MILESTONE) > 0


def test_show_twin_writes_png(twin, tmp_path):
    tpath = tmp_path / "t.json"
    twin.save(tpath)
    reg = tmp_path / "reg.json"
    reg.write_text(json.dumps({"model": "affine", "image_size": [512, 512], "A": [[3, 0, 0, 50], [0, 3, 0, 80]]}))
    out = tmp_path / "sub" / "twin.png"
    img = show_twin(tpath, out, registration_path=reg)
    back = cv2.imread(str(out))
    assert back is not None and back.shape == img.shape
    assert np.array_equal(back, img)
    assert not list(out.parent.glob(".*tmp"))


def test_bad_paths(twin, tmp_path):
    tpath = tmp_path / "t.json"
    twin.save(tpath)
    with pytest.raises(InputError, match=r"nope\.json: registration file not found"):
        show_twin(tpath, tmp_path / "x.png", registration_path=tmp_path / "nope.json")
    with pytest.raises(InputError, match=r"missing\.json: twin file not found"):
        show_twin(tmp_path / "missing.json", tmp_path / "x.png")
    with pytest.raises(InputError, match="unknown image type '.gif'"):
        write_image_atomic(tmp_path / "x.gif", np.zeros((4, 4, 3), np.uint8))
    assert not (tmp_path / "x.png").exists()
