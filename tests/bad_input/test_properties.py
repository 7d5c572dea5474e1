"""Property-based bad input (hypothesis): the config loader and every JSON reader, given a valid
input with any one field replaced by any JSON/TOML value (or any text at all), either accept it
or raise InputError naming the file, never another exception. And the strict writer never
produces text a strict parser rejects."""

from __future__ import annotations

import json
import math
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.bad_input.corpus import PHANTOM, REPO, set_path
from vistad import jsonio
from vistad.errors import ConfigError, InputError

SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**20), max_value=10**20),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
)
json_values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                           max_leaves=12)


def _paths(obj, prefix: str = "", depth: int = 0) -> list[str]:
    """Field paths into ``obj`` (the first two entries of each list, to keep the list short)."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            p = f"{prefix}.{k}" if prefix else k
            out.append(p)
            if depth < 3:
                out += _paths(v, p, depth + 1)
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:2]):
            p = f"{prefix}[{i}]"
            out.append(p)
            if depth < 3:
                out += _paths(v, p, depth + 1)
    return out


TWIN = json.loads((PHANTOM / "twin.json").read_text())
TWIN["centerline_mm"] = TWIN["centerline_mm"][:200]       # smaller examples, same schema
REG = json.loads((PHANTOM / "registration.json").read_text())
FID = json.loads((PHANTOM / "fiducials.json").read_text())
READERS = {
    "twin": (TWIN, lambda raw: __import__("vistad.twin.model", fromlist=["Twin"]).Twin.from_json(raw, source="T.json")),
    "registration": (REG, lambda raw: __import__("vistad.twin.projection", fromlist=["x"]).projection_from_json(raw, source="T.json")),
    "fiducials": (FID, lambda raw: __import__("vistad.twin.registration", fromlist=["x"]).fiducials_from_json(raw, source="T.json")),
}


def _accepts_or_names_the_file(read, raw) -> None:
    try:
        read(raw)
    except InputError as e:
        msg = str(e)
        assert msg.startswith("T.json: ") and "\n" not in msg, msg
        assert "Traceback" not in msg


@pytest.mark.parametrize("kind", sorted(READERS))
def test_the_good_inputs_read(kind):
    raw, read = READERS[kind]
    read(raw)


@pytest.mark.parametrize("kind", sorted(READERS))
@SETTINGS
@given(data=st.data())
def test_json_readers_one_field_replaced(kind, data):
    raw, read = READERS[kind]
    # top-level fields half the time (each is a whole class of mistakes), any nested one otherwise
    path = data.draw(st.one_of(st.sampled_from(sorted(raw)), st.sampled_from(_paths(raw))), label="field")
    value = data.draw(json_values, label="value")
    _accepts_or_names_the_file(read, set_path(raw, path, value))


@pytest.mark.parametrize("kind", sorted(READERS))
@SETTINGS
@given(value=json_values)
def test_json_readers_any_document(kind, value):
    _accepts_or_names_the_file(READERS[kind][1], value)


@SETTINGS
@given(text=st.one_of(st.text(max_size=40), st.binary(max_size=40).map(lambda b: b.decode("latin-1"))))
def test_strict_loads_any_text(text):
    try:
        jsonio.loads(text, source="F.json")
    except InputError as e:
        assert str(e).startswith("F.json: ")


plain_keyed = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.from_regex(r"[a-z_]{1,6}", fullmatch=True), inner, max_size=4)), max_leaves=12)


@SETTINGS
@given(value=plain_keyed)
def test_dumps_is_strict_or_names_the_non_finite_field(value):
    try:
        text = jsonio.dumps(value, where="out.json")
    except jsonio.NonFiniteError as e:
        msg = str(e)
        assert msg.startswith("out.json: field '") and ("nan" in msg or "inf" in msg)
        field = msg.split("field '", 1)[1].split("'", 1)[0]
        assert field == "<root>" or _lookup(value, field) is not None
        return
    back = json.loads(text, parse_constant=lambda c: pytest.fail(f"wrote {c}"))
    assert json.dumps(back, sort_keys=True) == json.dumps(json.loads(json.dumps(value)), sort_keys=True)


def _lookup(obj, field: str):
    """The non-finite float at ``field`` (``a.b[0]``) in obj, else None."""
    import re

    cur = obj
    for name, idx in re.findall(r"([^.\[\]]+)|\[(\d+)\]", field):
        try:
            cur = cur[int(idx)] if idx else cur[name]
        except (KeyError, IndexError, TypeError):
            return None
    return cur if isinstance(cur, float) and not math.isfinite(cur) else None


# -- the config loader ---------------------------------------------------------------------------

BENCH = tomllib.loads((REPO / "etc" / "vistad.toml").read_text())
toml_values = st.recursive(
    st.one_of(st.booleans(), st.integers(min_value=-(2**63), max_value=2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(min_size=1, max_size=6), inner, max_size=3)),
    max_leaves=8,
)


def _config_paths(raw, prefix: str = "") -> list[str]:
    out = []
    for k, v in raw.items():
        p = f"{prefix}.{k}" if prefix else k
        out.append(p)
        if isinstance(v, dict):
            out += _config_paths(v, p)
    return out


CONFIG_PATHS = _config_paths(BENCH)


def _load(raw) -> None:
    from vistad.config import load_config

    try:
        load_config(REPO / "etc" / "vistad.toml", raw=raw)
    except ConfigError as e:
        msg = str(e)
        assert "\n" not in msg and "Traceback" not in msg
        assert "vistad.toml" in msg or "[" in msg or "'" in msg, msg  # names the file or the key


def test_the_bench_config_loads():
    _load(BENCH)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_config_loader_one_key_replaced(data):
    path = data.draw(st.sampled_from(CONFIG_PATHS), label="key")
    value = data.draw(toml_values, label="value")
    raw = json.loads(json.dumps(BENCH))
    node = raw
    *parents, last = path.split(".")
    for p in parents:
        node = node[p]
    node[last] = value
    _load(raw)


@settings(max_examples=80, deadline=None)
@given(table=st.sampled_from(sorted(k for k, v in BENCH.items() if isinstance(v, dict))), key=st.text(st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=10), value=toml_values)
def test_config_loader_extra_key(table, key, value):
    # (keys with control characters: corpus case h13-config-key-with-newline, pending)
    raw = json.loads(json.dumps(BENCH))
    raw[table][key] = value
    _load(raw)
