"""The bad-input corpus, generated: every command and every file kind, each case a small mutation
of a known-good input set (:class:`Good`, whose own commands succeed: see
``test_good_inputs_pass``), so a failing case fails because of its one mistake.

A case builds its inputs in a fresh folder and returns :class:`Invocation`: the argv, the
strings the one error line must contain (the file or the key), the output path that must stay
absent or unchanged, and whether it runs in a subprocess. Cases whose fix lives in another
helper's files are in :data:`PENDING_OTHER_OWNERS` with the owner's name (xfail strict).
"""

from __future__ import annotations

import copy
import json
import re
import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
PHANTOM = REPO / "etc" / "phantoms" / "helix"


@dataclass(frozen=True)
class Invocation:
    argv: list[str]
    names: tuple[str, ...]                 # each must appear in the error line
    output: Path | None = None             # must be absent afterwards, or unchanged if it existed
    subprocess: bool = False
    timeout_s: float = 60.0


@dataclass(frozen=True)
class Case:
    id: str
    kind: str                              # the file kind / area (for the report's counts)
    build: Callable[[Path, "Good"], Invocation]
    owner: str | None = None               # PENDING: the helper whose files hold the fix
    why: str = ""


@dataclass
class Good:
    """A consistent set of valid inputs (written once per session)."""

    root: Path
    twin: Path = field(init=False)
    registration: Path = field(init=False)
    fiducials: Path = field(init=False)
    frames: Path = field(init=False)
    config: Path = field(init=False)
    recording: Path = field(init=False)
    mesh: Path = field(init=False)
    image_size: tuple[int, int] = field(init=False)

    def __post_init__(self) -> None:
        r = self.root
        r.mkdir(parents=True, exist_ok=True)
        self.twin = r / "twin.json"
        self.registration = r / "registration.json"
        self.fiducials = r / "fiducials.json"
        for src, dst in (("twin.json", self.twin), ("registration.json", self.registration), ("fiducials.json", self.fiducials)):
            shutil.copy(PHANTOM / src, dst)
        reg = json.loads(self.registration.read_text())
        self.image_size = (int(reg["image_size"][0]), int(reg["image_size"][1]))
        self.frames = r / "frames"
        write_frames(self.frames, 3, self.image_size)
        self.mesh = r / "tube.stl"
        write_tube_stl(self.mesh)
        self.recording = r / "recording.jsonl"
        self.recording.write_text("".join(json.dumps(x) + "\n" for x in recording_lines(20)))
        self.config = r / "vistad.toml"
        self.config.write_text(config_text(self))

    def json(self, which: str) -> Any:
        return json.loads(getattr(self, which).read_text())


# -- good inputs ----------------------------------------------------------------------------------

def write_frames(folder: Path, n: int, size: tuple[int, int], value: int = 180) -> None:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    img = np.full((size[1], size[0]), value, np.uint8)
    for i in range(n):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), img)


def tube_mesh():
    import trimesh

    return trimesh.creation.cylinder(radius=2.0, height=40.0, sections=24)


def write_tube_stl(path: Path, vertices: np.ndarray | None = None) -> None:
    m = tube_mesh()
    if vertices is not None:
        m.vertices = vertices
    with np.errstate(all="ignore"):  # normals of non-finite triangles, for the NaN cases
        path.write_bytes(m.export(file_type="stl"))


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    path.write_text("".join(f"v {float(a)!r} {float(b)!r} {float(c)!r}\n" for a, b, c in vertices) + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))


def recording_lines(n: int) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for i in range(n):
        out.append({
            "frame": i, "t": round(i / 15.0, 6),
            "detection": {"u": 100.0 + i, "v": 200.0, "confidence": 0.9}, "candidates": 1,
            "state": {"milestone": i // 5, "s_mm": 0.5 * i, "position_mm": [0.5 * i, 0.0, 0.0], "tangent": [1.0, 0.0, 0.0],
                      "confidence": 0.9, "stale_age_s": 0.0, "s_std_mm": None, "uncertain": False},
            "command": None,
            "latency_ms": {"queue": 1.0, "detect": 5.0, "localize": 0.2, "actuate": 0.01, "output": 0.0, "end_to_end": 6.2},
            "supervisor": "NAVIGATING", "stale": False,
        })
    return out


def config_text(g: Good, **over: str) -> str:
    """The simulated bench's config with this folder's files (absolute paths) and short limits."""
    text = (REPO / "etc" / "vistad.toml").read_text()
    text = text.replace('"phantoms/helix/twin.json"', json.dumps(str(g.twin)))
    text = text.replace('"phantoms/helix/registration.json"', json.dumps(str(g.registration)))
    text = text.replace('"../out/vistad-{session}.jsonl"', json.dumps(str(g.root / "run" / "vistad-{session}.jsonl")))
    # free UDP ports for the FRI link: tests (and other runs on this machine) never collide
    fri, robot = free_udp_port(), free_udp_port()
    for a, b in (("controller_port = 30201", f"controller_port = {robot}"), ("local_port = 30200", f"local_port = {fri}"),
                 ("bind_port = 30201", f"bind_port = {robot}"), ("client_port = 30200", f"client_port = {fri}")):
        assert a in text, a
        text = text.replace(a, b)
    # the bench's API: any free port and a token in this folder (never the user's ~/.config)
    api = {"port = 8470": "port = 0", 'token_file = "~/.config/vistad/api.token"': f"token_file = {json.dumps(str(g.root / 'api.token'))}"}
    for k, v in {**api, **over}.items():
        assert k in text, k
        text = text.replace(k, v)
    return text


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- helpers for the cases ------------------------------------------------------------------------

def sentinel(path: Path, text: str = "previous content\n") -> Path:
    """An existing output file whose content must survive the failed command."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def dump(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj, indent=1, allow_nan=True))
    return path


def set_path(obj: Any, dotted: str, value: Any) -> Any:
    """A deep copy of ``obj`` with ``dotted`` (``a.b[2].c``; value DELETE removes it) replaced."""
    obj = copy.deepcopy(obj)
    parts: list[str | int] = []
    for p in dotted.replace("]", "").split("."):
        head, *idx = p.split("[")
        parts.append(head)
        parts.extend(int(i) for i in idx)
    cur = obj
    for p in parts[:-1]:
        cur = cur[p]
    if value is DELETE:
        del cur[parts[-1]]
    else:
        cur[parts[-1]] = value
    return obj


DELETE = object()
NAN = float("nan")


# -- the corpus -----------------------------------------------------------------------------------

CASES: list[Case] = []
PENDING_OTHER_OWNERS: list[Case] = []


def case(id: str, kind: str, owner: str | None = None, why: str = ""):
    def deco(fn: Callable[[Path, Good], Invocation]) -> Callable[[Path, Good], Invocation]:
        (PENDING_OTHER_OWNERS if owner else CASES).append(Case(id, kind, fn, owner, why))
        return fn
    return deco


# ---- twin JSON (read by every command that takes --twin; here `vistad register`) ----------------

TWIN_MUTATIONS: list[tuple[str, str, Any, str]] = [
    # (id, field path, bad value, the key the error must name)
    ("actuator_milestones-number", "actuator_milestones", 3, "actuator_milestones"),
    ("actuator_milestones-string", "actuator_milestones", "abc", "actuator_milestones"),
    ("actuator_milestones-entry-list", "actuator_milestones[0]", [1, 2, 3], "actuator_milestones[0]"),
    ("actuator-position-short", "actuator_milestones[1].position_mm", [1, 2], "actuator_milestones[1].position_mm"),
    ("actuator-spin-zero", "actuator_milestones[2].spin_axis", [0, 0, 0], "actuator_milestones[2].spin_axis"),
    ("actuator-motor-sign-2", "actuator_milestones[0].motor_sign", 2, "actuator_milestones[0].motor_sign"),
    ("actuator-motor-sign-true", "actuator_milestones[0].motor_sign", True, "actuator_milestones[0].motor_sign"),
    ("provenance-list", "provenance", [1, 2], "provenance"),
    ("provenance-string", "provenance", "built by hand", "provenance"),
    ("extra-list", "extra", ["a"], "extra"),
    ("centerline-strings", "centerline_mm[3]", ["1", "2", "3"], "centerline_mm[3][0]"),
    ("centerline-bool", "centerline_mm[0][1]", True, "centerline_mm[0][1]"),
    ("centerline-ragged", "centerline_mm[2]", [1.0, 2.0], "centerline_mm"),
    ("centerline-one-point", "centerline_mm", [[0, 0, 0]], "centerline_mm"),
    ("centerline-null", "centerline_mm", None, "centerline_mm"),
    ("centerline-missing", "centerline_mm", DELETE, "centerline_mm"),
    ("milestones-number", "milestones_mm", 7, "milestones_mm"),
    ("tangents-not-unit", "tangents[1]", [2.0, 0.0, 0.0], "tangents[1]"),
    ("tangents-count", "tangents", [[1.0, 0.0, 0.0]], "tangents"),
    ("spacing-negative", "spacing_mm", -2.0, "spacing_mm"),
    ("spacing-string", "spacing_mm", "4", "spacing_mm"),
    ("spacing-bool", "spacing_mm", True, "spacing_mm"),
    ("milestone-s-decreasing", "milestone_s_mm[2]", 0.0, "milestone_s_mm[2]"),
    ("format-other", "format", "stl", "format"),
    ("format-version-newer", "format_version", 99, "format_version"),
    ("lumen-radius-negative", "lumen_radius_mm", -1.0, "lumen_radius_mm"),
    ("length-string", "length_mm", "long", "length_mm"),
]


def _twin_case(id_: str, fpath: str, value: Any, key: str) -> None:
    @case(f"twin-{id_}", "twin JSON")
    def build(d: Path, g: Good) -> Invocation:
        bad = dump(d / "twin.json", set_path(g.json("twin"), fpath, value))
        out = d / "reg.json"
        return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), key), out)


for _m in TWIN_MUTATIONS:
    _twin_case(*_m)


@case("twin-nan-literal", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "twin.json", set_path(g.json("twin"), "milestones_mm[1][0]", NAN))  # writes the NaN literal
    out = sentinel(d / "reg.json")
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), "NaN"), out)


@case("twin-not-object", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "twin.json", [1, 2, 3])
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), "JSON object"), out)


@case("twin-truncated", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = d / "twin.json"
    bad.write_text(g.twin.read_text()[:500])
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), "not JSON"), out)


@case("twin-empty-file", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = d / "twin.json"
    bad.write_text("")
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), "empty"), out)


@case("twin-binary", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = d / "twin.json"
    bad.write_bytes(b"\xff\xfe\x00garbage\x80")
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad),), out)


@case("twin-is-directory", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = d / "twin.json"
    bad.mkdir()
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(bad), "--fiducials", str(g.fiducials), "-o", str(out)], (str(bad), "directory"), out)


@case("twin-show-wrong-type", "twin JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "twin.json", set_path(g.json("twin"), "provenance", [1]))
    out = d / "twin.png"
    return Invocation(["twin", "show", str(bad), "-o", str(out)], (str(bad), "provenance"), out)


# ---- registration JSON (replay loads the twin, then the registration, before any frame) ---------

REG_MUTATIONS: list[tuple[str, str, Any, str]] = [
    ("model-unknown", "model", "orthographic", "model"),
    ("model-missing", "model", DELETE, "model"),
    ("image-size-negative", "image_size", [-1024, 1024], "image_size"),
    ("image-size-float", "image_size", [1024.5, 1024], "image_size"),
    ("image-size-string", "image_size", "1024x1024", "image_size"),
    ("K-strings", "K[0][0]", "3000", "K[0][0]"),
    ("K-lower", "K[1][0]", 5.0, "K"),
    ("R-not-rotation", "R[0][0]", 2.0, "R"),
    ("R-shape", "R", [[1, 0, 0], [0, 1, 0]], "R"),
    ("t-short", "t", [1.0, 2.0], "t"),
    ("t-null", "t", None, "t"),
]


def _reg_case(id_: str, fpath: str, value: Any, key: str) -> None:
    @case(f"registration-{id_}", "registration JSON")
    def build(d: Path, g: Good) -> Invocation:
        bad = dump(d / "registration.json", set_path(g.json("registration"), fpath, value))
        out = d / "states.jsonl"
        return Invocation(["replay", str(g.frames), "--twin", str(g.twin), "--registration", str(bad), "-o", str(out), "--quiet"],
                          (str(bad), key), out)


for _m in REG_MUTATIONS:
    _reg_case(*_m)


@case("registration-affine-degenerate", "registration JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "registration.json", {"model": "affine", "image_size": [1024, 1024], "A": [[1, 0, 0, 0], [2, 0, 0, 0]]})
    out = d / "states.jsonl"
    return Invocation(["replay", str(g.frames), "--twin", str(g.twin), "--registration", str(bad), "-o", str(out), "--quiet"], (str(bad), "A"), out)


def _behind(g: Good) -> dict[str, Any]:
    """The good registration turned around: the same source, looking the other way (R -> -R
    would not be a rotation; rotate 180 degrees about the image's v axis)."""
    reg = g.json("registration")
    flip = np.diag([-1.0, 1.0, -1.0])
    reg["R"] = (flip @ np.asarray(reg["R"])).tolist()
    reg["t"] = (flip @ np.asarray(reg["t"])).tolist()
    return reg


@case("registration-twin-behind-source-run", "registration JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "registration.json", _behind(g))
    cfg = d / "vistad.toml"
    cfg.write_text(config_text(g).replace(json.dumps(str(g.registration)), json.dumps(str(bad))))
    out = d / "summary.json"
    return Invocation(["run", "-c", str(cfg), "--summary", str(out)], (str(bad), "behind the X-ray source"), out)


# ---- fiducials JSON (`vistad register`) ---------------------------------------------------------

FID_MUTATIONS: list[tuple[str, str, Any, str]] = [
    ("points-number", "points", 4, "points"),
    ("points-three", "points", "FIRST3", "points"),
    ("point-not-object", "points[2]", [1, 2, 3], "points[2]"),
    ("point-twin-strings", "points[1].twin_mm", ["a", "b", "c"], "points[1].twin_mm"),
    ("point-image-short", "points[0].image_px", [3.0], "points[0].image_px"),
    ("point-image-outside", "points[0].image_px", [5000.0, 10.0], "image_px"),
    ("point-name-duplicate", "points[1].name", "DUP0", "points[1].name"),
    ("sid-negative", "sid_mm", -1000, "sid_mm"),
    ("pitch-string", "pixel_pitch_mm", "0.3", "pixel_pitch_mm"),
    ("model-unknown", "model", "fisheye", "model"),
    ("image-size-float", "image_size", [1024.0, 10.5], "image_size"),
    ("sid-missing-perspective", "sid_mm", DELETE, "sid_mm"),
]


def _fid_case(id_: str, fpath: str, value: Any, key: str) -> None:
    @case(f"fiducials-{id_}", "fiducials JSON")
    def build(d: Path, g: Good) -> Invocation:
        raw = g.json("fiducials")
        if value == "FIRST3":
            raw["points"] = raw["points"][:3]
            mutated = raw
        elif value == "DUP0":
            mutated = set_path(raw, fpath, raw["points"][0]["name"])
        else:
            mutated = set_path(raw, fpath, value)
        if id_ == "sid-missing-perspective":
            mutated["model"] = "perspective"
        bad = dump(d / "fiducials.json", mutated)
        out = sentinel(d / "reg.json") if id_.startswith("point") else d / "reg.json"
        return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(bad), "-o", str(out)], (str(bad), key), out)


for _m in FID_MUTATIONS:
    _fid_case(*_m)


@case("fiducials-collinear", "fiducials JSON")
def _(d: Path, g: Good) -> Invocation:
    raw = g.json("fiducials")
    for i, p in enumerate(raw["points"]):
        p["twin_mm"] = [10.0 * i, 0.0, 0.0]
    bad = dump(d / "fiducials.json", raw)
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(bad), "-o", str(out)], (str(bad), "collinear"), out)


@case("fiducials-infinity-literal", "fiducials JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = d / "fiducials.json"
    bad.write_text(g.fiducials.read_text().replace('"sid_mm":', '"sid_mm": Infinity, "x":', 1))
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(bad), "-o", str(out)], (str(bad), "Infinity"), out)


@case("register-output-is-directory", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    out = d / "regdir"
    out.mkdir()
    return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(g.fiducials), "-o", str(out)], (str(out), "directory"), None)


@case("register-output-parent-is-file", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    f = sentinel(d / "afile")
    out = f / "reg.json"
    return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(g.fiducials), "-o", str(out)], (str(f), "not a directory"), f)


# ---- meshes and centerline files (`vistad twin build`) ------------------------------------------

def _build(d: Path, mesh: Path, *names: str, out: Path | None = None, extra: tuple[str, ...] = ()) -> Invocation:
    out = out or d / "twin_out.json"
    return Invocation(["twin", "build", str(mesh), "-o", str(out), *extra], (str(mesh), *names), out)


@case("mesh-nan-vertices", "mesh")
def _(d: Path, g: Good) -> Invocation:
    m = tube_mesh()
    v = m.vertices.copy()
    v[3] = np.nan
    write_obj(d / "nan.obj", v, m.faces)
    return _build(d, d / "nan.obj", "non-finite vertex coordinates", out=sentinel(d / "twin_out.json"))


@case("mesh-inf-vertices-stl", "mesh")
def _(d: Path, g: Good) -> Invocation:
    v = tube_mesh().vertices.copy()
    v[0, 2] = np.inf
    write_tube_stl(d / "inf.stl", v)
    return _build(d, d / "inf.stl", "non-finite vertex coordinates")


@case("mesh-collinear", "mesh")
def _(d: Path, g: Good) -> Invocation:
    write_obj(d / "line.obj", np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]], float), np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]))
    return _build(d, d / "line.obj", "degenerate")


@case("mesh-planar", "mesh")
def _(d: Path, g: Good) -> Invocation:
    write_obj(d / "flat.obj", np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]], float), np.array([[0, 1, 2], [0, 2, 1], [1, 3, 2], [1, 2, 3]]))
    return _build(d, d / "flat.obj", "degenerate")


@case("mesh-open", "mesh")
def _(d: Path, g: Good) -> Invocation:
    import trimesh

    m = trimesh.creation.cylinder(radius=2.0, height=40.0, sections=24)
    keep = np.abs(m.face_normals[:, 2]) < 0.5            # the side wall only: two big open ends
    keep[::3] = False                                     # and holes in the wall
    write_obj(d / "open.obj", m.vertices, m.faces[keep])
    return _build(d, d / "open.obj", "not closed")


@case("mesh-empty-file", "mesh")
def _(d: Path, g: Good) -> Invocation:
    (d / "empty.stl").write_bytes(b"")
    return _build(d, d / "empty.stl", "empty")


@case("mesh-garbage-binary-stl", "mesh")
def _(d: Path, g: Good) -> Invocation:
    (d / "junk.stl").write_bytes(b"\x00" * 80 + struct.pack("<I", 1000) + b"\x01" * 50)
    return _build(d, d / "junk.stl")


@case("mesh-metres", "mesh")
def _(d: Path, g: Good) -> Invocation:
    write_tube_stl(d / "metres.stl", tube_mesh().vertices * 0.001)
    return _build(d, d / "metres.stl", "metres")


@case("mesh-micrometres", "mesh")
def _(d: Path, g: Good) -> Invocation:
    write_tube_stl(d / "um.stl", tube_mesh().vertices * 1000.0)
    return _build(d, d / "um.stl", "micrometres")


@case("mesh-unknown-suffix", "mesh")
def _(d: Path, g: Good) -> Invocation:
    shutil.copy(g.mesh, d / "tube.vtk")
    return _build(d, d / "tube.vtk", "unknown geometry file type")


@case("mesh-missing", "mesh")
def _(d: Path, g: Good) -> Invocation:
    return _build(d, d / "nope.stl", "not found")


@case("mesh-is-directory", "mesh")
def _(d: Path, g: Good) -> Invocation:
    (d / "dir.stl").mkdir()
    return _build(d, d / "dir.stl", "directory")


@case("points-csv-bad-row", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    (d / "pts.csv").write_text("x,y,z\n0,0,0\n1,2,three\n2,4,6\n")
    return _build(d, d / "pts.csv", "line 3")


@case("points-csv-one-point", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    (d / "pts.csv").write_text("0,0,0\n")
    return _build(d, d / "pts.csv", "at least 2")


@case("points-csv-nan", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    (d / "pts.csv").write_text("0,0,0\n10,nan,0\n20,0,0\n")
    return _build(d, d / "pts.csv", "NaN")


@case("markups-not-json", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    (d / "c.mrk.json").write_text("{'markups': []")
    return _build(d, d / "c.mrk.json", "not JSON")


@case("markups-nan-literal", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    (d / "c.mrk.json").write_text('{"markups": [{"type": "Curve", "controlPoints": [{"position": [0, 0, NaN]}, {"position": [10, 0, 0]}]}]}')
    return _build(d, d / "c.mrk.json", "NaN")


@case("markups-closed-curve", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    dump(d / "c.mrk.json", {"markups": [{"type": "ClosedCurve", "controlPoints": [{"position": [0, 0, 0]}, {"position": [10, 0, 0]}]}]})
    return _build(d, d / "c.mrk.json", "markups[0].type")


@case("markups-position-strings", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    dump(d / "c.mrk.json", {"markups": [{"type": "Curve", "controlPoints": [{"position": ["0", 0, 0]}, {"position": [10, 0, 0]}]}]})
    return _build(d, d / "c.mrk.json", "markups[0].controlPoints[0].position")


@case("markups-coordinate-system", "centerline file")
def _(d: Path, g: Good) -> Invocation:
    dump(d / "c.mrk.json", {"markups": [{"type": "Curve", "coordinateSystem": "XYZ", "controlPoints": [{"position": [0, 0, 0]}, {"position": [10, 0, 0]}]}]})
    return _build(d, d / "c.mrk.json", "coordinateSystem")


@case("twin-build-output-is-directory", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    (d / "pts.csv").write_text("".join(f"{i},{0.2 * i * i},0\n" for i in range(60)))
    out = d / "outdir"
    out.mkdir()
    return Invocation(["twin", "build", str(d / "pts.csv"), "-o", str(out)], (str(out), "directory"), None)


# ---- config (`vistad check-config`, `vistad run`) -----------------------------------------------

def _cfg(d: Path, g: Good, text: str) -> Path:
    p = d / "vistad.toml"
    p.write_text(text)
    return p


CONFIG_EDITS: list[tuple[str, str, str, tuple[str, ...]]] = [
    # (id, replace this, with this, names)
    ("syntax", "[daemon]", "[daemon", ("vistad.toml",)),
    ("unknown-table", "[daemon]", "[deamon]\nx = 1\n[daemon]", ("deamon",)),
    ("unknown-key", "exit_when_done = true", "exit_when_done = true\nexit_when_don = 1", ("exit_when_don",)),
    ("wrong-type", "detector_threads = 1", 'detector_threads = "one"', ("detector_threads",)),
    ("out-of-range", "budget_ms = 33.0", "budget_ms = -5.0", ("budget_ms",)),
    ("unknown-plugin", 'use = "blob"', 'use = "blobby"', ("blobby",)),
    ("plugin-option-unknown", "robot_length_mm = 6.8", "robot_lenght_mm = 6.8", ("robot_lenght_mm",)),
    ("plugin-option-type", "frequency_hz = 5.0", 'frequency_hz = "fast"', ("frequency_hz",)),
    ("missing-twin-file", "TWINPATH", '"/nonexistent/twin.json"', ("/nonexistent/twin.json",)),
    ("workspace-shape", "workspace_min_mm = [-150.0, -150.0, -60.0]", "workspace_min_mm = [-150.0, -150.0]", ("workspace_min_mm",)),
    ("loop-choice", 'loop = "uvloop"', 'loop = "trio"', ("loop",)),
]


def _config_case(id_: str, old: str, new: str, names: tuple[str, ...]) -> None:
    @case(f"config-{id_}", "config")
    def build(d: Path, g: Good) -> Invocation:
        text = config_text(g)
        old_ = json.dumps(str(g.twin)) if old == "TWINPATH" else old
        assert old_ in text, old_
        p = _cfg(d, g, text.replace(old_, new, 1))
        return Invocation(["check-config", "-c", str(p)], names if id_ != "syntax" else (str(p),))


for _m in CONFIG_EDITS:
    _config_case(*_m)


@case("config-twin-wrong-type", "config")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "twin.json", set_path(g.json("twin"), "actuator_milestones", 3))
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.twin)), json.dumps(str(bad))))
    return Invocation(["check-config", "-c", str(p)], (str(bad), "actuator_milestones"))


@case("config-not-utf8", "config")
def _(d: Path, g: Good) -> Invocation:
    p = d / "vistad.toml"
    p.write_bytes(b"[daemon]\nlog_level = \"\xff\xfe\"\n")
    return Invocation(["check-config", "-c", str(p)], (str(p),))


@case("config-missing-file", "config")
def _(d: Path, g: Good) -> Invocation:
    return Invocation(["check-config", "-c", str(d / "none.toml")], (str(d / "none.toml"), "not found"))


@case("config-run-missing-registration", "config", )
def _(d: Path, g: Good) -> Invocation:
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.registration)), json.dumps(str(d / "none.json"))))
    out = d / "summary.json"
    return Invocation(["run", "-c", str(p), "--summary", str(out)], (str(d / "none.json"),), out)


@case("run-recording-path-is-directory", "recordings")
def _(d: Path, g: Good) -> Invocation:
    (d / "recdir").mkdir()
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.root / "run" / "vistad-{session}.jsonl")), json.dumps(str(d / "recdir"))))
    return Invocation(["run", "-c", str(p)], (str(d / "recdir"), "[output.recording]"), subprocess=True)


@case("run-recording-exists", "recordings")
def _(d: Path, g: Good) -> Invocation:
    rec = sentinel(d / "rec.jsonl")
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.root / "run" / "vistad-{session}.jsonl")), json.dumps(str(rec))))
    return Invocation(["run", "-c", str(p)], (str(rec), "overwrite"), rec, subprocess=True)


@case("run-api-port-in-use", "config")
def _(d: Path, g: Good) -> Invocation:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    _HELD_SOCKETS.append(s)  # held until the session ends
    p = _cfg(d, g, config_text(g, **{"port = 8470": f"port = {port}"}))
    return Invocation(["run", "-c", str(p), "--log-level", "error"], ("[api]", f"port = {port}", "127.0.0.1"), subprocess=True)


_HELD_SOCKETS: list[Any] = []


# ---- videos and image folders (`vistad replay`) --------------------------------------------------

def _replay(d: Path, g: Good, video: Path, *names: str, extra: tuple[str, ...] = (), out: Path | None = None) -> Invocation:
    out = out or d / "states.jsonl"
    return Invocation(["replay", str(video), "--twin", str(g.twin), "--registration", str(g.registration), "-o", str(out), "--quiet", *extra],
                      names, out)


@case("video-missing", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, d / "none.mp4", str(d / "none.mp4"), "not found")


@case("video-empty-folder", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    (d / "frames").mkdir()
    return _replay(d, g, d / "frames", str(d / "frames"), "no images")


@case("video-folder-of-text", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    (d / "frames").mkdir()
    (d / "frames" / "notes.txt").write_text("hello")
    return _replay(d, g, d / "frames", str(d / "frames"))


@case("video-not-a-video", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    (d / "clip.mp4").write_bytes(b"this is not a video" * 100)
    return _replay(d, g, d / "clip.mp4", str(d / "clip.mp4"), out=sentinel(d / "states.jsonl"))


@case("replay-roi-garbage", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--roi", extra=("--roi", "a,b,c,d"))


@case("replay-roi-inverted", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--roi", extra=("--roi", "500,500,100,100"))


@case("replay-unknown-detector", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--detector", "blobby", extra=("--detector", "blobby"))


@case("replay-unknown-localizer", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--localizer", extra=("--localizer", "gps"))


@case("replay-truth-missing", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, str(d / "truth.jsonl"), extra=("--truth", str(d / "truth.jsonl")))


# ---- recordings (`vistad report`) ----------------------------------------------------------------

def _report(d: Path, rec: Path, *names: str, out: Path | None = None) -> Invocation:
    out = out or d / "report.html"
    return Invocation(["report", str(rec), "-o", str(out)], (str(rec), *names), out)


@case("recording-not-json", "recordings")
def _(d: Path, g: Good) -> Invocation:
    rec = d / "rec.jsonl"
    rec.write_text(g.recording.read_text().replace("\n", "\n{oops\n", 1))
    return _report(d, rec, "line 2")


@case("recording-empty", "recordings")
def _(d: Path, g: Good) -> Invocation:
    (d / "rec.jsonl").write_text("")
    return _report(d, d / "rec.jsonl")


@case("recording-array-lines", "recordings")
def _(d: Path, g: Good) -> Invocation:
    (d / "rec.jsonl").write_text("[1, 2]\n[3]\n")
    return _report(d, d / "rec.jsonl", "line 1")


@case("recording-frame-not-int", "recordings")
def _(d: Path, g: Good) -> Invocation:
    lines = recording_lines(5)
    lines[2]["frame"] = "two"
    (d / "rec.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return _report(d, d / "rec.jsonl", "line 3")


@case("recording-is-directory", "recordings")
def _(d: Path, g: Good) -> Invocation:
    (d / "rec.jsonl").mkdir()
    return _report(d, d / "rec.jsonl", "folder", out=d / "r.html")


@case("report-budget-nan", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    out = d / "report.html"
    return Invocation(["report", str(g.recording), "-o", str(out), "--budget-ms", "nan"], ("--budget-ms",), out)


# ---- pending: the fix is in another helper's files (xfail strict; XPASS after their merge) --------

@case("replay-fps-nan", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--fps", extra=("--fps", "nan"))


@case("replay-fps-negative", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    return _replay(d, g, g.frames, "--fps", extra=("--fps", "-15"))


@case("replay-roi-outside-image", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    w, h = g.image_size
    return _replay(d, g, g.frames, "--roi", extra=("--roi", f"{w + 10},{h + 10},{w + 100},{h + 100}"))


@case("replay-frames-smaller-than-registration", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    write_frames(d / "small", 2, (g.image_size[0] // 2, g.image_size[1] // 2))
    return _replay(d, g, d / "small", str(d / "small"), str(g.registration))


@case("replay-frames-larger-than-registration", "video / image folder")
def _(d: Path, g: Good) -> Invocation:
    write_frames(d / "big", 2, (g.image_size[0] + 64, g.image_size[1]))
    return _replay(d, g, d / "big", str(d / "big"), str(g.registration))


@case("replay-truth-not-objects", "recordings")
def _(d: Path, g: Good) -> Invocation:
    (d / "truth.jsonl").write_text("[1, 2]\n3\n")
    return _replay(d, g, g.frames, str(d / "truth.jsonl"), extra=("--truth", str(d / "truth.jsonl")))


@case("replay-output-is-directory", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    (d / "outdir").mkdir()
    return Invocation(["replay", str(g.frames), "--twin", str(g.twin), "--registration", str(g.registration), "-o", str(d / "outdir"), "--quiet"],
                      (str(d / "outdir"), "directory"))


@case("replay-registration-behind-source", "registration JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "registration.json", _behind(g))
    out = d / "states.jsonl"
    return Invocation(["replay", str(g.frames), "--twin", str(g.twin), "--registration", str(bad), "-o", str(out), "--quiet"],
                      (str(bad), "behind the X-ray source"), out)


@case("check-config-registration-behind-source", "registration JSON")
def _(d: Path, g: Good) -> Invocation:
    bad = dump(d / "registration.json", _behind(g))
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.registration)), json.dumps(str(bad))))
    return Invocation(["check-config", "-c", str(p)], (str(bad), "behind the X-ray source"))


@case("check-config-yolo-model-missing", "config")
def _(d: Path, g: Good) -> Invocation:
    p = _cfg(d, g, config_text(g).replace('[detector]\nuse = "blob"', '[detector]\nuse = "yolo"\n[detector.yolo]\nmodel = "/nonexistent/model.onnx"'))
    return Invocation(["check-config", "-c", str(p)], ("/nonexistent/model.onnx",))


@case("recording-latency-string", "recordings")
def _(d: Path, g: Good) -> Invocation:
    lines = recording_lines(5)
    lines[1]["latency_ms"] = "fast"
    (d / "rec.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return _report(d, d / "rec.jsonl", "latency_ms")


@case("recording-state-list", "recordings")
def _(d: Path, g: Good) -> Invocation:
    lines = recording_lines(5)
    lines[3]["state"] = [1, 2]
    (d / "rec.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return _report(d, d / "rec.jsonl", "state")


@case("report-output-is-directory", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    (d / "outdir").mkdir()
    return Invocation(["report", str(g.recording), "-o", str(d / "outdir")], (str(d / "outdir"), "directory"))


@case("twin-build-spacing-negative", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    out = d / "twin_out.json"  # an option error names the option (the mesh is not at fault)
    return Invocation(["twin", "build", str(g.mesh), "-o", str(out), "--spacing", "-1"], ("--spacing",), out)


@case("twin-build-inlet-short", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    out = d / "twin_out.json"  # an option error names the option (the mesh is not at fault)
    return Invocation(["twin", "build", str(g.mesh), "-o", str(out), "--inlet", "1,2"], ("--inlet",), out)


@case("register-model-choice", "ROI / fps / options")
def _(d: Path, g: Good) -> Invocation:
    out = d / "reg.json"
    return Invocation(["register", "--twin", str(g.twin), "--fiducials", str(g.fiducials), "-o", str(out), "--model", "fisheye"], ("--model",), out)


@case("run-summary-is-directory", "outputs (-o)")
def _(d: Path, g: Good) -> Invocation:
    (d / "sumdir").mkdir()
    rec = d / "rec.jsonl"
    p = _cfg(d, g, config_text(g).replace(json.dumps(str(g.root / "run" / "vistad-{session}.jsonl")), json.dumps(str(rec)))
             .replace("max_run_s = 900.0", "max_run_s = 1.0"))
    # the recording must not even start: a run whose summary cannot be written is refused up front
    return Invocation(["run", "-c", str(p), "--summary", str(d / "sumdir"), "--log-level", "error"], (str(d / "sumdir"), "directory"), rec,
                      subprocess=True)


@case("config-key-with-newline", "config")
def _(d: Path, g: Good) -> Invocation:
    p = _cfg(d, g, config_text(g).replace("[daemon]\n", '[daemon]\n"bad\\nkey" = 1\n', 1))
    return Invocation(["check-config", "-c", str(p)], ("daemon",))


@case("run-fri-port-in-use", "config")
def _(d: Path, g: Good) -> Invocation:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    _HELD_SOCKETS.append(s)
    text = config_text(g)
    text = re.sub(r"(?m)^local_port = \d+", f"local_port = {port}", text)
    text = re.sub(r"(?m)^client_port = \d+", f"client_port = {port}", text)
    p = _cfg(d, g, text)
    return Invocation(["run", "-c", str(p), "--log-level", "error"], ("output.fri.local_port", str(port), "Address already in use"), subprocess=True)


ALL_CASES: list[Case] = CASES + PENDING_OTHER_OWNERS
