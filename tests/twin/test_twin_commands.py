"""`vistad twin build` / `vistad twin show` through argparse, as cli.py will call them."""

from __future__ import annotations

import argparse
import json

import pytest

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin import commands
from vistad.twin.model import Twin


@pytest.fixture()
def parser():
    p = argparse.ArgumentParser(prog="vistad")
    commands.register(p.add_subparsers(dest="command"))
    return p


def _run(parser, argv):
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture()
def csv_path(tmp_path):
    path = tmp_path / "arc.csv"
    path.write_text("\n".join(f"{x},{y},{z}" for x, y, z in get_phantom("arc").sample(1.0)))
    return path


def test_build_prints_summary(parser, arc_stl, tmp_path, capsys):
    out = tmp_path / "twin.json"
    assert _run(parser, ["twin", "build", str(arc_stl), "-o", str(out), "--retention", "0.90", "--magnet-distance", "80"]) == 0
    text = capsys.readouterr().out
    tw = Twin.load(out)
    assert f"{tw.length_mm:.2f} mm" in text
    assert f"milestones {tw.n_milestones}" in text
    assert "90% retention" in text and "deg held-axis mismatch" in text and "time" in text
    assert tw.provenance["parameters"]["actuator"]["distance_mm"] == 80.0


def test_build_options(parser, csv_path, tmp_path):
    out = tmp_path / "t.json"
    end = get_phantom("arc").point_at(get_phantom("arc").length_mm)
    assert _run(parser, ["twin", "build", str(csv_path), "-o", str(out), "--spacing", "6",
                         "--inlet", ",".join(map(str, end)), "--lead", "2", "--approach", "0,-1,0"]) == 0
    tw = Twin.load(out)
    assert tw.spacing_mm == 6.0
    assert abs(tw.milestones_mm[0] - end).max() < 1e-4  # the file keeps 4 decimals
    assert json.loads(out.read_text())["provenance"]["parameters"]["inlet_mm"] == pytest.approx(list(end))


def test_spacing_and_retention_exclude_each_other(parser, csv_path, tmp_path, capsys):
    # a spacing in mm and a retention: refused before any geometry work (--retention goes with
    # --spacing uniform|adaptive)
    with pytest.raises(InputError, match="both given"):
        _run(parser, ["twin", "build", str(csv_path), "-o", str(tmp_path / "x.json"), "--spacing", "5", "--retention", "0.95"])
    assert not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit):
        parser.parse_args(["twin", "build", str(csv_path), "-o", "x.json", "--retention", "0.8"])
    with pytest.raises(SystemExit):
        parser.parse_args(["twin", "build", str(csv_path), "-o", "x.json", "--inlet", "1,2"])
    with pytest.raises(SystemExit):
        parser.parse_args(["twin", "build", str(csv_path), "-o", "x.json", "--spacing", "sometimes"])
    assert "expected a positive number of mm, 'uniform' or 'adaptive'" in capsys.readouterr().err


def test_user_mistakes_raise_input_error(parser, tmp_path):
    with pytest.raises(InputError, match=r"nope\.stl: file not found"):
        _run(parser, ["twin", "build", str(tmp_path / "nope.stl"), "-o", str(tmp_path / "t.json")])
    assert not (tmp_path / "t.json").exists()


def test_show(parser, csv_path, tmp_path, capsys):
    tw = tmp_path / "t.json"
    _run(parser, ["twin", "build", str(csv_path), "-o", str(tw)])
    png = tmp_path / "t.png"
    assert _run(parser, ["twin", "show", str(tw), "-o", str(png), "--panel", "300"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "600x600" in capsys.readouterr().out
    with pytest.raises(InputError, match="registration file not found"):
        _run(parser, ["twin", "show", str(tw), "--registration", str(tmp_path / "r.json"), "-o", str(png)])
