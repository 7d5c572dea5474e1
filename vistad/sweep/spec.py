"""A sweep spec (TOML): a base config, seeds, and axes of dotted config keys.

    base = "../vistad.toml"            # relative to the spec
    seeds = [0, 1, 2]                  # or seeds = 20 (0..19)
    seed_keys = ["sim.seed", "source.sim.seed"]   # where a run's seed goes (this is the default)

    [set]                              # overrides applied to every run
    "daemon.max_run_s" = 300.0

    [axes]                             # the matrix: every combination of values is one cell
    "actuation.use" = ["rotation", "margin"]
    "source.sim.drop_rate" = [0.0, 0.05]
    base = ["../vistad.toml", "../examples/sinusoid.toml"]   # a whole config per value

A cell is one combination of axis values; each cell runs once per seed. A run's key is a hash of
its overrides as written (base, [set], the cell's values) and its seed, not of the spec's layout,
so a spec that grows an axis value or a seed reuses every run it already has. Paths in ``base``, ``navigation.twin`` and
``navigation.registration`` values are relative to the spec file; the results keep them as written.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vistad.errors import InputError

# keys whose string values are file paths, resolved relative to the spec (as the spec's reader expects)
PATH_KEYS = frozenset({"base", "navigation.twin", "navigation.registration"})
DEFAULT_SEED_KEYS = ("sim.seed", "source.sim.seed")
SPEC_KEYS = ("base", "seeds", "seed_keys", "set", "axes", "name", "description", "compare", "notes")
MAX_RUNS = 1_000_000

Scalar = str | int | float | bool


@dataclass(frozen=True)
class Run:
    """One closed-loop bench run: a cell's axis values and a seed."""

    cell: tuple[tuple[str, Scalar], ...]   # (axis key, value as written in the spec), spec order
    seed: int
    key: str                               # hash of the resolved overrides and the seed

    @property
    def cell_label(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.cell) or "(base)"


@dataclass(frozen=True)
class SweepSpec:
    path: Path
    base: Path
    seeds: tuple[int, ...]
    seed_keys: tuple[str, ...]
    seed_keys_explicit: bool
    fixed: dict[str, Scalar]                  # [set], paths resolved
    axes: dict[str, tuple[Scalar, ...]]       # values as written
    name: str = ""
    description: str = ""
    compare: str | None = None                # the axis the report compares side by side
    notes: dict[str, str] = field(default_factory=dict)   # axis value -> a note the report shows beside it
    base_written: str = ""                    # `base` as written in the spec
    fixed_written: dict[str, Scalar] = field(default_factory=dict)   # [set] as written

    # -- the matrix ------------------------------------------------------------------------------
    def cells(self) -> list[tuple[tuple[str, Scalar], ...]]:
        keys = list(self.axes)
        return [tuple(zip(keys, combo)) for combo in itertools.product(*(self.axes[k] for k in keys))]

    def runs(self) -> list[Run]:
        out = []
        for cell in self.cells():
            # keyed by the values as written (relative paths stay relative): the spec and its
            # results can move together, to another folder or machine, and still resume
            written = {"base": self.base_written, **self.fixed_written, **dict(cell)}
            for seed in self.seeds:
                out.append(Run(cell, seed, run_key(written, seed)))
        return out

    def overrides(self, cell: tuple[tuple[str, Scalar], ...]) -> dict[str, Scalar]:
        """The dotted-key overrides of one cell: [set] first, then the cell's values (paths resolved)."""
        out = dict(self.fixed)
        for k, v in cell:
            out[k] = self.resolve_value(k, v)
        out.setdefault("base", str(self.base))
        return out

    def resolve_value(self, key: str, value: Scalar) -> Scalar:
        if key in PATH_KEYS and isinstance(value, str):
            p = Path(value).expanduser()
            return str(p if p.is_absolute() else (self.path.parent / p).resolve())
        return value


def run_key(overrides: dict[str, Any], seed: int) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of the overrides (as written) and the seed."""
    blob = json.dumps({"overrides": overrides, "seed": seed}, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _is_scalar(v: Any) -> bool:
    return isinstance(v, (str, int, float, bool)) and not (isinstance(v, float) and not math.isfinite(v))


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a sweep spec; every mistake is an InputError naming the file, the key, the
    value and what was expected."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: sweep spec not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a sweep spec (TOML)") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (expected a TOML sweep spec)") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read the sweep spec ({e.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: not valid TOML: {e}") from None
    path = path.resolve()
    unknown = sorted(set(raw) - set(SPEC_KEYS))
    if unknown:
        raise InputError(f"{path}: key '{unknown[0]}' is unknown; expected {', '.join(SPEC_KEYS)}")

    base_v = raw.get("base")
    if not isinstance(base_v, str) or not base_v:
        raise InputError(f"{path}: base = {base_v!r}: expected the path of a vistad config (relative to the spec)")
    base = Path(base_v).expanduser()
    base = base if base.is_absolute() else (path.parent / base).resolve()
    if not base.is_file():
        raise InputError(f"{path}: base = {base_v!r}: config file not found ({base})")

    seeds_v = raw.get("seeds", 1)
    if isinstance(seeds_v, bool):
        seeds_v = None
    if isinstance(seeds_v, int):
        if not 1 <= seeds_v <= MAX_RUNS:
            raise InputError(f"{path}: seeds = {seeds_v}: expected a count from 1 to {MAX_RUNS} or a list of integers")
        seeds = tuple(range(seeds_v))
    elif isinstance(seeds_v, list) and seeds_v and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds_v):
        if len(set(seeds_v)) != len(seeds_v):
            raise InputError(f"{path}: seeds = {seeds_v}: a seed appears twice")
        seeds = tuple(seeds_v)
    else:
        raise InputError(f"{path}: seeds = {seeds_v!r}: expected a count (seeds = 20) or a non-empty list of integers >= 0 (seeds = [0, 1, 2])")

    sk = raw.get("seed_keys")
    if sk is None:
        seed_keys, explicit = DEFAULT_SEED_KEYS, False
    elif isinstance(sk, list) and all(isinstance(k, str) and _dotted_ok(k) for k in sk):
        seed_keys, explicit = tuple(sk), True
    else:
        raise InputError(f"{path}: seed_keys = {sk!r}: expected a list of dotted config keys such as [\"sim.seed\"]")

    fixed_raw = raw.get("set", {})
    if not isinstance(fixed_raw, dict):
        raise InputError(f"{path}: set = {fixed_raw!r}: expected a table of dotted config keys ([set])")
    axes_raw = raw.get("axes", {})
    if not isinstance(axes_raw, dict):
        raise InputError(f"{path}: axes = {axes_raw!r}: expected a table of dotted config keys ([axes])")
    axes_raw = _flatten(axes_raw)
    fixed_raw = _flatten(fixed_raw)
    axes: dict[str, tuple[Scalar, ...]] = {}
    for key, values in axes_raw.items():
        if not _dotted_ok(key):
            raise InputError(f"{path}: [axes] key {key!r}: expected a dotted config key such as \"actuation.use\"")
        if not isinstance(values, list) or not values:
            raise InputError(f"{path}: [axes] \"{key}\" = {values!r}: expected a non-empty list of values")
        for v in values:
            if not _is_scalar(v):
                raise InputError(f"{path}: [axes] \"{key}\" = {values!r}: value {v!r} is not a string, number or boolean")
        if len({json.dumps(v) for v in values}) != len(values):
            raise InputError(f"{path}: [axes] \"{key}\" = {values!r}: a value appears twice")
        if key in seed_keys:
            raise InputError(f"{path}: [axes] \"{key}\" is a seed key; list seeds in `seeds` instead")
        axes[key] = tuple(values)
    fixed: dict[str, Scalar] = {}
    for key, v in fixed_raw.items():
        if not _dotted_ok(key):
            raise InputError(f"{path}: [set] key {key!r}: expected a dotted config key such as \"daemon.max_run_s\"")
        if key == "base":
            raise InputError(f"{path}: [set] base: give the base config as the top-level `base` key")
        if key in axes:
            raise InputError(f"{path}: [set] \"{key}\" is also an axis; keep it in one place")
        if not (_is_scalar(v) or (isinstance(v, list) and all(_is_scalar(x) for x in v))):
            raise InputError(f"{path}: [set] \"{key}\" = {v!r}: expected a string, number, boolean or a list of them")
        fixed[key] = v  # type: ignore[assignment]
    n = len(seeds)
    for values in axes.values():
        n *= len(values)
    if n > MAX_RUNS:
        raise InputError(f"{path}: the matrix has {n} runs; at most {MAX_RUNS} expected")

    compare = raw.get("compare")
    if compare is not None and (not isinstance(compare, str) or compare not in axes):
        raise InputError(f"{path}: compare = {compare!r}: expected one of the axis keys ({', '.join(axes) or 'none'})")
    notes_raw = raw.get("notes", {})
    if not isinstance(notes_raw, dict) or not all(isinstance(v, str) for v in notes_raw.values()):
        raise InputError(f"{path}: notes = {notes_raw!r}: expected a table of axis value = \"note\" strings ([notes])")
    spec = SweepSpec(
        path=path, base=base, seeds=seeds, seed_keys=seed_keys, seed_keys_explicit=explicit, fixed={},
        axes=axes, name=str(raw.get("name", path.stem)), description=str(raw.get("description", "")),
        compare=compare, notes=dict(notes_raw), base_written=base_v, fixed_written=dict(fixed),
    )
    object.__setattr__(spec, "fixed", {k: spec.resolve_value(k, v) for k, v in fixed.items()})
    return spec


def _dotted_ok(key: str) -> bool:
    parts = key.split(".")
    return bool(key) and all(p.strip() == p and p for p in parts)


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """TOML lets ``[axes.actuation] use = [...]`` stand for ``"actuation.use" = [...]``: both mean one key."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out
