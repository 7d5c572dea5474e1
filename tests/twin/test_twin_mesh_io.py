"""Geometry readers: meshes, points CSV, Slicer curves, and every bad-input case."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from structlog.testing import capture_logs

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom, tube_mesh
from vistad.twin.mesh_io import (
    load_geometry,
    load_markups_curve,
    load_mesh,
    load_points_csv,
)


@pytest.fixture(scope="module")
def arc_mesh():
    return get_phantom("arc").mesh()


@pytest.mark.parametrize("suffix", ["stl", "obj", "ply"])
def test_mesh_formats_load_the_same_solid(tmp_path, arc_mesh, suffix):
    path = tmp_path / f"arc.{suffix}"
    arc_mesh.export(path)
    g = load_geometry(path)
    assert g.kind == "mesh" and g.mesh.is_watertight
    assert g.mesh.volume == pytest.approx(arc_mesh.volume, rel=1e-6)
    assert g.warnings == ()
    assert len(g.sha256) == 64


def test_disconnected_pieces_keep_the_largest(tmp_path, arc_mesh):
    blob = trimesh.creation.icosphere(subdivisions=2, radius=2.0)
    blob.apply_translation([200.0, 0.0, 0.0])  # far from the arc: a segmentation speck
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([arc_mesh, blob]).export(path)
    with capture_logs() as logs:
        g = load_mesh(path)
    assert len(g.mesh.faces) == len(arc_mesh.faces)
    assert g.details["pieces"] == 2
    ev = [e for e in logs if e["event"] == "mesh_pieces_dropped"]
    assert len(ev) == 1 and ev[0]["log_level"] == "warning"
    assert ev[0]["dropped"][0]["faces"] == len(blob.faces)
    assert ev[0]["dropped"][0]["area_mm2"] == pytest.approx(blob.area, rel=1e-3)
    assert "dropped" in g.warnings[0] and "two.stl" in g.warnings[0]


def test_overlapping_pieces_are_kept_together(tmp_path):
    a = tube_mesh(np.linspace([0, 0, 0], [30.0, 0, 0], 61), 1.05)
    b = tube_mesh(np.linspace([15.0, 0, 0], [30.0, 15.0, 0], 43), 1.05)
    path = tmp_path / "y.stl"
    trimesh.util.concatenate([a, b]).export(path)
    g = load_mesh(path)
    assert len(g.mesh.faces) == len(a.faces) + len(b.faces)
    assert g.warnings == ()


def test_small_hole_is_repaired(tmp_path, arc_mesh):
    holed = arc_mesh.copy()
    holed.update_faces(np.arange(len(holed.faces)) != 100)
    assert not holed.is_watertight
    path = tmp_path / "holed.stl"
    holed.export(path)
    g = load_mesh(path)
    assert g.mesh.is_watertight and g.mesh.volume > 0
    assert "repaired" in g.warnings[0]


def test_open_tube_is_refused(tmp_path):
    closed = tube_mesh(np.linspace([0, 0, 0], [30.0, 0, 0], 31), 1.05)
    # drop both caps (the faces using the two centre vertices)
    caps = np.isin(closed.faces, [len(closed.vertices) - 1, len(closed.vertices) - 2]).any(axis=1)
    closed.update_faces(~caps)
    path = tmp_path / "open.stl"
    closed.export(path)
    with pytest.raises(InputError, match=r"open\.stl: the mesh is not closed \(\d+ open edges"):
        load_mesh(path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.stl"
    path.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.stl: the file is empty"):
        load_geometry(path)


def test_empty_mesh(tmp_path):
    path = tmp_path / "nothing.stl"
    path.write_text("solid nothing\nendsolid nothing\n")
    with pytest.raises(InputError, match=r"nothing\.stl: .*(empty|cannot read)"):
        load_mesh(path)


def test_metres_are_detected(tmp_path, arc_mesh):
    m = arc_mesh.copy()
    m.apply_scale(0.001)
    path = tmp_path / "metres.stl"
    m.export(path)
    with pytest.raises(InputError, match=r"metres\.stl: .*looks like metres; scale by 1000"):
        load_mesh(path)


def test_unreadable_mesh(tmp_path):
    path = tmp_path / "garbage.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x01\x02")
    with pytest.raises(InputError, match=r"garbage\.ply: .*"):
        load_mesh(path)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(InputError, match=r"nope\.stl: file not found"):
        load_geometry(tmp_path / "nope.stl")
    d = tmp_path / "dir.stl"
    d.mkdir()
    with pytest.raises(InputError, match=r"dir\.stl: is a directory"):
        load_geometry(d)


def test_unknown_suffix(tmp_path):
    path = tmp_path / "vessel.vtk"
    path.write_text("x")
    with pytest.raises(InputError, match=r"vessel\.vtk: unknown geometry file type '\.vtk'"):
        load_geometry(path)


# -- points CSV ---------------------------------------------------------------------------------

def test_csv_with_and_without_header(tmp_path):
    pts = get_phantom("arc").sample(5.0)
    a = tmp_path / "a.csv"
    a.write_text("\n".join(f"{x},{y},{z}" for x, y, z in pts))
    b = tmp_path / "b.csv"
    b.write_text("x,y,z\n" + "\n".join(f"{x}, {y}, {z}" for x, y, z in pts))
    c = tmp_path / "c.csv"
    c.write_text("id;z;y;x\n" + "\n".join(f"{i};{z};{y};{x}" for i, (x, y, z) in enumerate(pts)))
    for path in (a, b, c):
        g = load_points_csv(path)
        assert g.kind == "points"
        np.testing.assert_allclose(g.points_mm, pts)


def test_csv_bad_rows(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("x,y,z\n0,0,0\n1,2\n")
    with pytest.raises(InputError, match=r"bad\.csv: line 3 has 2 values"):
        load_points_csv(path)
    path.write_text("0,0,0\n1,two,3\n")
    with pytest.raises(InputError, match=r"bad\.csv: line 2 .* not three numbers"):
        load_points_csv(path)
    path.write_text("x,y,z\n0,0,0\n")
    with pytest.raises(InputError, match=r"bad\.csv: 1 point\(s\)"):
        load_points_csv(path)
    path.write_text("0,0,0\n0.01,0.02,0.0\n0.05,0.01,0\n")
    with pytest.raises(InputError, match="looks like metres"):
        load_points_csv(path)


# -- Slicer markups -----------------------------------------------------------------------------

def _markups(path, pts, cs="LPS", **extra):
    doc = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [{"type": "Curve", "coordinateSystem": cs, **extra,
                     "controlPoints": [{"id": str(i + 1), "position": list(map(float, p))} for i, p in enumerate(pts)]}],
    }
    path.write_text(json.dumps(doc))
    return path


def test_markups_lps_and_ras(tmp_path):
    pts = get_phantom("arc").sample(4.0)
    lps = load_markups_curve(_markups(tmp_path / "lps.mrk.json", pts, "LPS"))
    np.testing.assert_allclose(lps.points_mm, pts)
    ras = load_markups_curve(_markups(tmp_path / "ras.mrk.json", pts, "RAS"))
    # RAS -> LPS: x and y change sign, z stays
    np.testing.assert_allclose(ras.points_mm, pts * [-1.0, -1.0, 1.0])
    assert ras.details["file_frame"] == "RAS" and ras.details["frame"] == "LPS"


def test_markups_micrometres_are_scaled(tmp_path):
    pts = get_phantom("arc").sample(4.0)
    g = load_markups_curve(_markups(tmp_path / "um.mrk.json", pts * 1000.0, coordinateUnits="um"))
    np.testing.assert_allclose(g.points_mm, pts)


def test_markups_bad_input(tmp_path):
    p = tmp_path / "bad.mrk.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match=r"bad\.mrk\.json: not JSON"):
        load_markups_curve(p)
    p.write_text(json.dumps({"markups": []}))
    with pytest.raises(InputError, match="missing key 'markups'"):
        load_markups_curve(p)
    _markups(p, [[0, 0, 0], [10, 0, 0]], "IJK")
    with pytest.raises(InputError, match="coordinateSystem' = 'IJK'"):
        load_markups_curve(p)
    doc = json.loads(p.read_text())
    doc["markups"][0]["coordinateSystem"] = "LPS"
    doc["markups"][0]["controlPoints"][1]["position"] = [1, 2]
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"controlPoints\[1\]\.position"):
        load_markups_curve(p)
    doc["markups"][0]["type"] = "ClosedCurve"
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="ClosedCurve"):
        load_markups_curve(p)


def _obj(path, v, f):
    path.write_text("".join(f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in v) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    return path


def test_nan_vertices_are_named_as_such_not_as_open_edges(tmp_path, arc_mesh):
    v = np.array(arc_mesh.vertices, dtype=float)
    v[7] = np.nan
    p = _obj(tmp_path / "nan.obj", v, arc_mesh.faces)
    with pytest.raises(InputError, match=r"nan\.obj: the mesh has non-finite vertex coordinates .* in 1 of \d+ vertices \(first: vertex 7\)"):
        load_mesh(p)


@pytest.mark.parametrize("name, verts, why", [
    ("line", [[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]], "lie on one line"),
    ("flat", [[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], "lie in one plane"),
])
def test_degenerate_mesh_is_one_error_naming_the_file_without_warnings(tmp_path, name, verts, why):
    import warnings

    p = _obj(tmp_path / f"{name}.obj", np.array(verts, float), np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a library RuntimeWarning would fail the test
        with pytest.raises(InputError, match=rf"{name}\.obj: the mesh is degenerate: .*{why}"):
            load_mesh(p)
