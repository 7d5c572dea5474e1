"""Strict JSON in and out: every file vistad writes parses with a strict parser, every file it
reads is checked field by field, and every problem is one line naming the file and the field.

Writing
    :func:`dumps` refuses NaN and Infinity (``allow_nan=False``) and names the field path of the
    first non-finite value (``twin.json: field 'milestone_s_mm[3]' = nan ...``); numpy scalars and
    arrays are written as numbers and lists. :func:`write_json`, :func:`write_jsonl` and
    :func:`write_text` replace the target atomically (a temp file in the same folder, fsync,
    ``os.replace``): a reader, or a crash, sees the old file or the complete new one, never half.
    :func:`atomic_open` is the same for a file written piece by piece (a replay's lines).
    :func:`check_output_path` is the ``-o`` check to run before the work: a folder, a parent that
    is a file, or an unwritable folder is one clear line, not a traceback from ``os.replace``.

Reading
    :func:`read_json` / :func:`iter_jsonl` parse strictly (no ``NaN``/``Infinity`` literals, UTF-8)
    and turn every OS or syntax problem into :class:`~vistad.errors.InputError` naming the file
    (and the line). :class:`Node` is the small schema helper: a JSON value plus where it came
    from, with typed accessors (``number``, ``integer``, ``string``, ``boolean``, ``array``,
    ``mapping``, ``sequence``, ``items``) that check type, range and shape and name the field
    path in the error (``twin.json: key 'actuator_milestones[2].position_mm' = 'x', expected
    [x, y, z] (3 numbers)``).

Errors are :class:`InputError` (the CLI prints one ``vistad: error:`` line and exits 2).
:class:`NonFiniteError` is also a ``ValueError``, so code that caught ``json.dumps``' own
``ValueError`` keeps working.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from vistad.errors import InputError

__all__ = [
    "NonFiniteError", "dumps", "read_bytes", "dumps_line", "finite_or_none", "write_json", "write_jsonl", "write_text",
    "atomic_open", "check_output_path", "read_json", "loads", "iter_jsonl", "Node", "REQUIRED",
]

_REPR_MAX = 60


class NonFiniteError(InputError, ValueError):
    """A value to be written is NaN or infinite (JSON has no such numbers)."""


# -- writing --------------------------------------------------------------------------------

def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _find_nonfinite(o: Any, path: str = "") -> tuple[str, Any] | None:
    """The field path and value of the first NaN/Infinity in ``o`` (depth first), else None."""
    if isinstance(o, (float, np.floating)):
        return None if math.isfinite(o) else (path, o)
    if isinstance(o, np.ndarray):
        if o.dtype.kind in "fc" and not np.all(np.isfinite(o)):
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(o))[0])
            return path + "".join(f"[{i}]" for i in idx), o[idx]
        return None
    if isinstance(o, dict):
        for k, v in o.items():
            hit = _find_nonfinite(v, f"{path}.{k}" if path else str(k))
            if hit:
                return hit
    elif isinstance(o, (list, tuple)):
        for i, v in enumerate(o):
            hit = _find_nonfinite(v, f"{path}[{i}]")
            if hit:
                return hit
    return None


def dumps(obj: Any, *, where: str = "<json>", indent: int | None = None) -> str:
    """``json.dumps`` that refuses NaN/Infinity, naming ``where`` (the file) and the field path."""
    try:
        return json.dumps(obj, allow_nan=False, default=_default, indent=indent,
                          separators=None if indent is not None else (",", ":"))
    except ValueError:
        hit = _find_nonfinite(obj)
        if hit is None:
            raise
        field, value = hit
        raise NonFiniteError(
            f"{where}: field '{field or '<root>'}' = {float(value)!r} is not a finite number; "
            "refusing to write invalid JSON (JSON has no NaN or Infinity)"
        ) from None


def dumps_line(obj: Any, *, where: str = "<jsonl>") -> str:
    """One compact JSONL line (with its newline), strict like :func:`dumps`."""
    return dumps(obj, where=where) + "\n"


def finite_or_none(o: Any) -> Any:
    """A copy with every NaN/Infinity replaced by ``None`` (for streams that must not stop on a
    bad value, e.g. a recording of simulator truth; files written by commands use :func:`dumps`)."""
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.ndarray):
        return finite_or_none(o.tolist())
    if isinstance(o, dict):
        return {k: finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite_or_none(v) for v in o]
    return o


def check_output_path(path: str | Path, what: str = "output file") -> Path:
    """Fail early, in one line, when ``path`` cannot become a file: it is a folder, its parent
    is a file, or the folder cannot be written. Creates missing parent folders."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory; expected the path of the {what} to write (e.g. {path / 'out.json'})")
    parent = path.parent
    for p in (parent, *parent.parents):
        if p.exists():
            if not p.is_dir():
                raise InputError(f"{path}: cannot create the {what}: {p} is a file, not a directory")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create the folder for the {what} ({e.strerror or e})") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write the {what}: folder {parent} is not writable")
    return path


@contextlib.contextmanager
def atomic_open(path: str | Path, what: str = "output file", mode: str = "w") -> Iterator[IO]:
    """Open a temp file beside ``path``; on a clean exit fsync it and rename it over ``path``.
    On an exception (or a crash) ``path`` is untouched and the temp file is removed."""
    path = check_output_path(path, what)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise InputError(f"{path}: cannot write the {what} ({e.strerror or e})") from None
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are ordinary files
        try:
            os.replace(tmp, path)
        except IsADirectoryError:  # a folder appeared there since check_output_path
            raise InputError(f"{path}: is a directory; expected the path of the {what} to write") from None
        except OSError as e:
            raise InputError(f"{path}: cannot write the {what} ({e.strerror or e})") from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | Path, text: str, what: str = "output file") -> None:
    """Write ``text`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, what) as f:
        f.write(text)


def write_json(path: str | Path, obj: Any, *, indent: int | None = 1, what: str = "output file") -> None:
    """Write one JSON document atomically; NaN/Infinity anywhere is a :class:`NonFiniteError`
    naming the file and the field, and the target is left as it was."""
    text = dumps(obj, where=str(path), indent=indent)  # before touching the disk
    write_text(path, text + "\n", what)


def write_jsonl(path: str | Path, objs: Iterable[Any], what: str = "output file") -> int:
    """Write JSON lines atomically (all or nothing); returns the number of lines."""
    n = 0
    with atomic_open(path, what) as f:
        for n, o in enumerate(objs, start=1):
            f.write(dumps_line(o, where=f"{path}: line {n}"))
    return n


# -- reading --------------------------------------------------------------------------------

def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON (JSON has no NaN or Infinity)")


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):  # 1e400: valid JSON syntax, but it reads as inf
        raise ValueError(f"{text} is beyond the range of a number (it would read as infinity)")
    return v


def loads(text: str | bytes, source: str = "<json>") -> Any:
    """Strict ``json.loads``: NaN/Infinity literals, and numbers that overflow to infinity, are
    errors; errors name ``source``."""
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8-sig")
        return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
    except UnicodeDecodeError:
        raise InputError(f"{source}: not a UTF-8 text file; expected JSON") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{source}: not JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except ValueError as e:  # from _reject_constant, or an integer too long to parse
        raise InputError(f"{source}: not valid JSON ({e})") from None
    except RecursionError:
        raise InputError(f"{source}: JSON nested too deeply") from None


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """A file's bytes; not found / a folder / unreadable is one line naming the file."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory; expected a {what}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read the {what} ({e.strerror or e})") from None


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """Read and strictly parse a JSON file (errors: one line naming the file)."""
    path = Path(path)
    data = read_bytes(path, what)
    if not data.strip():
        raise InputError(f"{path}: the {what} is empty; expected JSON")
    return loads(data, source=str(path))


def iter_jsonl(path: str | Path, what: str = "JSONL file") -> Iterator[tuple[int, Any]]:
    """``(line number, value)`` for each non-blank line of a JSON-lines file, strictly parsed;
    a bad line is an error naming ``FILE: line N``."""
    path = Path(path)
    data = read_bytes(path, what)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file; expected a {what} (one JSON object per line)") from None
    for n, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            yield n, loads(line, source=f"{path}: line {n}")


# -- the schema helper ----------------------------------------------------------------------

class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= _REPR_MAX else r[: _REPR_MAX - 3] + "..."


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Node:
    """A JSON value and where it came from: ``source`` (the file, maybe ``FILE: line N``) and
    ``path`` (the field path inside it, ``a.b[2]``). Accessors take a key of this object, check
    the child's type/range/shape and return plain Python/numpy values; a missing key returns
    ``default`` or, when it is :data:`REQUIRED`, is an error. ``null`` counts as missing only
    where ``allow_null`` says so."""

    __slots__ = ("value", "source", "path")

    def __init__(self, value: Any, source: str, path: str = "") -> None:
        self.value = value
        self.source = source
        self.path = path

    # -- where and errors
    def key_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else key

    def error(self, message: str) -> InputError:
        """An InputError about this node: ``SOURCE: key 'PATH' message``."""
        where = f"key '{self.path}' " if self.path else ""
        return InputError(f"{self.source}: {where}{message}")

    def _bad(self, key: str, value: Any, expected: str) -> InputError:
        return InputError(f"{self.source}: key '{self.key_path(key)}' = {_short(value)}, expected {expected}")

    # -- structure
    def expect_object(self, expected: str = "a JSON object {...}") -> "Node":
        if not isinstance(self.value, dict):
            if self.path:
                raise InputError(f"{self.source}: key '{self.path}' = {_short(self.value)}, expected {expected}")
            raise InputError(f"{self.source}: the file holds {_json_type(self.value)}, expected {expected}")
        return self

    def has(self, key: str) -> bool:
        return isinstance(self.value, dict) and key in self.value

    def _get(self, key: str, default: Any, allow_null: bool) -> tuple[bool, Any]:
        """(present, value); raises for a missing required key."""
        self.expect_object()
        if key not in self.value or (allow_null and self.value[key] is None):
            if default is REQUIRED:
                raise InputError(f"{self.source}: missing key '{self.key_path(key)}'")
            return False, default
        return True, self.value[key]

    def child(self, key: str | int) -> "Node":
        if isinstance(key, int):
            return Node(self.value[key], self.source, self.key_path(key))
        present, v = self._get(key, REQUIRED, allow_null=False)
        return Node(v, self.source, self.key_path(key))

    def mapping(self, key: str, default: Any = REQUIRED, *, allow_null: bool = True) -> dict | Any:
        """A JSON object (returned as a dict)."""
        present, v = self._get(key, default, allow_null)
        if present and not isinstance(v, dict):
            raise self._bad(key, v, "a JSON object {...}")
        return v

    def sequence(self, key: str, default: Any = REQUIRED, *, allow_null: bool = True, min_len: int = 0) -> list | Any:
        """A JSON array (returned as a list)."""
        present, v = self._get(key, default, allow_null)
        if present:
            if not isinstance(v, list):
                raise self._bad(key, v, "a JSON array [...]")
            if len(v) < min_len:
                raise self._bad(key, v, f"a list of at least {min_len} entries")
        return v

    def items(self, key: str, default: Any = REQUIRED, *, allow_null: bool = True, min_len: int = 0) -> list["Node"]:
        """The entries of an array of objects, each as a Node (``key[i]``)."""
        seq = self.sequence(key, default, allow_null=allow_null, min_len=min_len)
        if not isinstance(seq, list):  # absent: the default (None or an empty list)
            return []
        out = []
        for i, v in enumerate(seq):
            n = Node(v, self.source, f"{self.key_path(key)}[{i}]")
            if not isinstance(v, dict):
                raise InputError(f"{self.source}: key '{n.path}' = {_short(v)}, expected a JSON object {{...}}")
            out.append(n)
        return out

    # -- scalars
    def number(self, key: str, default: Any = REQUIRED, *, allow_null: bool = False, minimum: float | None = None,
               maximum: float | None = None, positive: bool = False, unit: str = "") -> float | Any:
        """A finite number (int or float, not a bool) within the bounds given."""
        present, v = self._get(key, default, allow_null)
        if not present:
            return v
        want = _range_text(minimum, maximum, positive, unit, "a number")
        if not _is_number(v):
            raise self._bad(key, v, want)
        try:
            f = float(v)
        except OverflowError:
            raise self._bad(key, v, want) from None
        if not math.isfinite(f) or (positive and f <= 0) or (minimum is not None and f < minimum) or (maximum is not None and f > maximum):
            raise self._bad(key, v, want)
        return f

    def integer(self, key: str, default: Any = REQUIRED, *, allow_null: bool = False, minimum: int | None = None,
                maximum: int | None = None, choices: Sequence[int] | None = None) -> int | Any:
        """An integer (a JSON number without a fraction; ``2.0`` is accepted, ``true`` is not)."""
        present, v = self._get(key, default, allow_null)
        if not present:
            return v
        want = ("one of " + ", ".join(map(str, choices))) if choices else _range_text(minimum, maximum, False, "", "an integer")
        if not _is_number(v) or (isinstance(v, float) and not (math.isfinite(v) and v.is_integer())):
            raise self._bad(key, v, want)
        i = int(v)
        if (choices is not None and i not in choices) or (minimum is not None and i < minimum) or (maximum is not None and i > maximum):
            raise self._bad(key, v, want)
        return i

    def string(self, key: str, default: Any = REQUIRED, *, allow_null: bool = False, choices: Sequence[str] | None = None) -> str | Any:
        present, v = self._get(key, default, allow_null)
        if not present:
            return v
        want = ("one of " + ", ".join(repr(c) for c in choices)) if choices else "a string"
        if not isinstance(v, str) or (choices is not None and v not in choices):
            raise self._bad(key, v, want)
        return v

    def boolean(self, key: str, default: Any = REQUIRED, *, allow_null: bool = False) -> bool | Any:
        present, v = self._get(key, default, allow_null)
        if present and not isinstance(v, bool):
            raise self._bad(key, v, "true or false")
        return v

    # -- numeric arrays
    def array(self, key: str, shape: tuple[int | None, ...], default: Any = REQUIRED, *, allow_null: bool = False,
              min_rows: int = 0, expected: str | None = None) -> np.ndarray | Any:
        """A rectangular array of finite numbers as float64; ``None`` in ``shape`` is any length
        (at least ``min_rows`` for the first axis). Strings, booleans, nulls and ragged rows are
        errors naming the first bad element."""
        present, v = self._get(key, default, allow_null)
        if not present:
            return v
        want = expected or _shape_text(shape, min_rows)
        bad = _first_non_number(v, len(shape))
        if bad is not None:
            sub, value = bad
            if sub:
                raise InputError(f"{self.source}: key '{self.key_path(key)}{sub}' = {_short(value)}, expected a number ({want} in '{self.key_path(key)}')")
            raise self._bad(key, v, want)
        try:
            a = np.asarray(v, dtype=float)
        except (ValueError, OverflowError):  # ragged rows
            raise self._bad(key, v, want) from None
        if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)) or (a.ndim and a.shape[0] < min_rows):
            raise InputError(f"{self.source}: key '{self.key_path(key)}' has shape {list(a.shape)}, expected {want}")
        if not np.all(np.isfinite(a)):
            idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            raise InputError(f"{self.source}: key '{self.key_path(key)}{''.join(f'[{i}]' for i in idx)}' is not a finite number")
        return a


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def _first_non_number(v: Any, ndim: int, sub: str = "") -> tuple[str, Any] | None:
    """Where (``[i][j]``) and what the first element that is not a number is, for an array of
    ``ndim`` nested lists; ``('', v)`` when the nesting itself is wrong."""
    if ndim == 0:
        return None if _is_number(v) else (sub, v)
    if not isinstance(v, list):
        return (sub, v) if sub else ("", v)
    if ndim == 1:
        for i, x in enumerate(v):
            if not _is_number(x):
                return f"{sub}[{i}]", x
        return None
    for i, row in enumerate(v):
        hit = _first_non_number(row, ndim - 1, f"{sub}[{i}]")
        if hit is not None:
            return hit
    return None


def _range_text(minimum, maximum, positive, unit, noun) -> str:
    u = f" {unit}" if unit else ""
    if positive:
        return f"a positive number{u}" if noun == "a number" else f"a positive {noun[2:]}"
    if minimum is not None and maximum is not None:
        return f"{noun} in [{minimum}, {maximum}]{u}"
    if minimum is not None:
        return f"{noun} >= {minimum}{u}"
    if maximum is not None:
        return f"{noun} <= {maximum}{u}"
    return f"{noun}{u}"


def _shape_text(shape: tuple[int | None, ...], min_rows: int) -> str:
    if shape == (None, 3):
        return f"a list of [x, y, z] rows (at least {max(min_rows, 1)})"
    if len(shape) == 1 and shape[0] is not None:
        return f"a list of {shape[0]} numbers"
    if len(shape) == 1:
        return f"a list of numbers (at least {max(min_rows, 1)})"
    dims = "x".join("N" if s is None else str(s) for s in shape)
    return f"a {dims} array of numbers"
