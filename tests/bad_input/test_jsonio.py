"""vistad.jsonio: strict writing (the field path of a non-finite value), atomic writes (old file or
complete new one; a folder as target is one line), strict reading and the Node schema helper."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from vistad import jsonio
from vistad.errors import InputError


def test_dumps_names_the_field_of_a_non_finite_value():
    obj = {"a": [1.0, {"b": [0.0, float("nan")]}]}
    with pytest.raises(jsonio.NonFiniteError, match=r"^x\.json: field 'a\[1\]\.b\[1\]' = nan is not a finite number"):
        jsonio.dumps(obj, where="x.json")
    with pytest.raises(ValueError):  # also a ValueError, for code that caught json.dumps' own
        jsonio.dumps({"t": np.float32("inf")})
    with pytest.raises(jsonio.NonFiniteError, match=r"field 'm\[1\]\[0\]'"):
        jsonio.dumps({"m": np.array([[0.0, 1.0], [np.inf, 2.0]])})


def test_dumps_writes_numpy_as_numbers():
    text = jsonio.dumps({"a": np.float32(1.5), "b": np.int64(3), "c": np.arange(3), "d": np.bool_(True)})
    assert json.loads(text) == {"a": 1.5, "b": 3, "c": [0, 1, 2], "d": True}


def test_finite_or_none():
    assert jsonio.finite_or_none({"a": [float("nan"), 1.0], "b": np.array([np.inf])}) == {"a": [None, 1.0], "b": [None]}


def test_write_json_refuses_nan_and_leaves_the_old_file(tmp_path):
    p = tmp_path / "t.json"
    p.write_text("old\n")
    with pytest.raises(jsonio.NonFiniteError, match=str(p)):
        jsonio.write_json(p, {"x": float("nan")})
    assert p.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["t.json"]


def test_write_json_atomic_and_mode(tmp_path):
    p = tmp_path / "sub" / "t.json"
    jsonio.write_json(p, {"x": 1})
    assert json.loads(p.read_text()) == {"x": 1}
    umask = os.umask(0)
    os.umask(umask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_output_is_a_directory_is_one_line(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    with pytest.raises(InputError, match=r"is a directory; expected the path of the registration file"):
        jsonio.write_json(d, {"x": 1}, what="registration file")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match=r"is a file, not a directory"):
        jsonio.check_output_path(f / "a.json")


def test_atomic_open_failure_leaves_target_and_no_temp(tmp_path):
    p = tmp_path / "s.jsonl"
    p.write_text("old\n")
    with pytest.raises(RuntimeError):
        with jsonio.atomic_open(p) as f:
            f.write("half")
            raise RuntimeError("boom")
    assert p.read_text() == "old\n" and sorted(os.listdir(tmp_path)) == ["s.jsonl"]


def test_write_jsonl_names_the_line(tmp_path):
    p = tmp_path / "s.jsonl"
    with pytest.raises(jsonio.NonFiniteError, match=r"s\.jsonl: line 2: field 't'"):
        jsonio.write_jsonl(p, [{"t": 0.0}, {"t": float("nan")}])
    assert not p.exists()
    assert jsonio.write_jsonl(p, [{"t": 0.0}, {"t": 1.0}]) == 2
    assert p.read_text() == '{"t":0.0}\n{"t":1.0}\n'


@pytest.mark.parametrize("text,match", [
    ('{"a": NaN}', "NaN is not valid JSON"),
    ('{"a": -Infinity}', "-Infinity is not valid JSON"),
    ('{"a": 1', "not JSON"),
    ('{"a": [1.0, 1e400]}', "1e400 is beyond the range"),
    ('{"a": -1.5E+999}', "beyond the range"),
    (b"\xff\xfe", "not a UTF-8"),
])
def test_strict_loads(text, match):
    with pytest.raises(InputError, match=match):
        jsonio.loads(text, source="f.json")


def test_read_json_file_errors(tmp_path):
    with pytest.raises(InputError, match="twin file not found"):
        jsonio.read_json(tmp_path / "none.json", "twin file")
    with pytest.raises(InputError, match="is a directory"):
        jsonio.read_json(tmp_path, "twin file")
    (tmp_path / "e.json").write_text("  \n")
    with pytest.raises(InputError, match="empty"):
        jsonio.read_json(tmp_path / "e.json", "twin file")


def test_iter_jsonl_names_the_line(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_text('{"a": 1}\n\n{"a": 2\n')
    it = jsonio.iter_jsonl(p)
    assert next(it) == (1, {"a": 1})
    with pytest.raises(InputError, match=r"r\.jsonl: line 3: not JSON"):
        next(it)


def test_node_accessors_name_the_field():
    n = jsonio.Node({"a": {"b": [1, 2, "x"]}, "k": True, "s": 3, "f": 2.0, "arr": [[1, 2, 3], [4, 5, 6]], "o": []}, "f.json")
    a = n.child("a")
    with pytest.raises(InputError, match=r"f\.json: key 'a\.b\[2\]' = 'x', expected a number"):
        a.array("b", (3,))
    with pytest.raises(InputError, match=r"key 'k' = True, expected a number"):
        n.number("k")
    assert n.integer("f") == 2
    with pytest.raises(InputError, match=r"key 's' = 3, expected one of 1, -1"):
        n.integer("s", choices=(1, -1))
    with pytest.raises(InputError, match=r"key 'o' = \[\], expected a JSON object"):
        n.mapping("o")
    with pytest.raises(InputError, match=r"missing key 'zz'"):
        n.string("zz")
    assert n.number("zz", None) is None
    assert n.array("arr", (None, 3)).shape == (2, 3)
    with pytest.raises(InputError, match=r"key 'arr' has shape \[2, 3\], expected a 3x3 array"):
        n.array("arr", (3, 3))
    with pytest.raises(InputError, match=r"the file holds an array, expected"):
        jsonio.Node([1], "f.json").number("x")
    assert [i.path for i in jsonio.Node({"p": [{}, {}]}, "f").items("p")] == ["p[0]", "p[1]"]


def test_node_number_huge_and_nonfinite():
    n = jsonio.Node({"h": 10**400, "n": float("nan")}, "f.json")
    with pytest.raises(InputError, match="key 'h'"):
        n.number("h")
    with pytest.raises(InputError, match="key 'n'"):
        n.number("n")
    with pytest.raises(InputError, match=r"key 'n' = nan, expected a positive number of mm"):
        n.number("n", positive=True, unit="of mm")
