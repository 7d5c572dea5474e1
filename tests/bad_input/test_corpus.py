"""Every bad input in the corpus (tests/bad_input/corpus.py): exit code 2, exactly one stderr
line ``vistad: error: ...`` naming the file or key, no traceback, no library warning, and the
output path absent afterwards or unchanged (no temp file left beside it).

Most cases drive ``vistad.cli.main`` in-process (fast); the ``subprocess`` ones run the real
command line (the daemon's signal handling and logging are part of what they check). The
PENDING_OTHER_OWNERS cases are xfail(strict=True): the fix is in another helper's files, and
they turn into XPASS (a loud failure: move them to CASES) once that fix is merged."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from tests.bad_input.corpus import CASES, PENDING_OTHER_OWNERS, REPO, Case, Good, Invocation

KINDS = {"config", "mesh", "centerline file", "twin JSON", "registration JSON", "fiducials JSON", "video / image folder",
         "ROI / fps / options", "recordings", "outputs (-o)"}


@pytest.fixture(scope="session")
def good(tmp_path_factory) -> Good:
    return Good(tmp_path_factory.mktemp("good-inputs"))


def _snapshot(path: Path | None):
    if path is None or not path.exists():
        return None
    if path.is_dir():
        return ("dir", sorted(p.name for p in path.iterdir()))
    return ("file", path.read_bytes())


def _leftovers(path: Path | None) -> list[str]:
    """Temp files an interrupted atomic write would leave beside ``path``."""
    if path is None or not path.parent.is_dir():
        return []
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.") and p.name.endswith(".tmp"))


def _is_log_record(line: str) -> bool:
    try:
        rec = json.loads(line)
    except ValueError:
        return False
    if not isinstance(rec, dict) or "event" not in rec:
        return False
    assert "exception" not in rec, f"a log record carries a traceback: {line}"
    return True


def run_cli(inv: Invocation, capsys) -> tuple[int, str, list[str]]:
    """(exit code, stderr, visible warnings) of one invocation."""
    if inv.subprocess:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        env.pop("NOTIFY_SOCKET", None)
        p = subprocess.run([sys.executable, "-c", "import sys; from vistad.cli import main; sys.exit(main())", *inv.argv],
                           capture_output=True, text=True, timeout=inv.timeout_s, env=env, cwd=str(REPO))
        return p.returncode, p.stderr, []
    from vistad.cli import main

    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rc = main(list(inv.argv))
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 1
    err = capsys.readouterr().err
    visible = [f"{w.category.__name__}: {w.message}" for w in caught if issubclass(w.category, (RuntimeWarning, UserWarning))]
    return rc, err, visible


def check_case(c: Case, tmp_path: Path, good: Good, capsys) -> None:
    inv = c.build(tmp_path, good)
    before = _snapshot(inv.output)
    rc, err, visible = run_cli(inv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err, err
    assert rc == 2, f"exit {rc}, stderr:\n{err}"
    if inv.argv[0] == "run":
        # the daemon logs while it starts: its log records (JSON lines, none carrying an
        # exception) may precede the one error line
        lines = [ln for ln in lines if not _is_log_record(ln)]
    assert len(lines) == 1, f"expected exactly one stderr line, got {len(lines)}:\n{err}"
    line = lines[0]
    assert line.startswith("vistad: error: "), line
    for name in inv.names:
        assert name in line, f"the error line does not name {name!r}: {line}"
    assert not visible, f"library warnings reached the user: {visible}"
    assert _snapshot(inv.output) == before, f"{inv.output} was written or changed by a failed command"
    assert _leftovers(inv.output) == [], f"temp files left beside {inv.output}"


@pytest.mark.parametrize("c", CASES, ids=[c.id for c in CASES])
def test_bad_input(c: Case, tmp_path: Path, good: Good, capsys) -> None:
    check_case(c, tmp_path, good, capsys)


def test_no_case_is_left_pending() -> None:
    """Cases whose fix belonged to another area were strict xfails while they waited; all are
    fixed now. A new pending case must be fixed, not parked."""
    assert not PENDING_OTHER_OWNERS, [f"{c.owner}: {c.id}" for c in PENDING_OTHER_OWNERS]


def test_the_corpus_is_large_and_covers_every_kind() -> None:
    ids = [c.id for c in CASES + PENDING_OTHER_OWNERS]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    assert len(ids) >= 60, len(ids)
    assert {c.kind for c in CASES} == KINDS
    assert all(c.owner and c.why for c in PENDING_OTHER_OWNERS)


# -- the good inputs the cases mutate really are good ------------------------------------------------

GOOD_COMMANDS = {
    "register": lambda g, d: ["register", "--twin", str(g.twin), "--fiducials", str(g.fiducials), "-o", str(d / "reg.json")],
    "replay": lambda g, d: ["replay", str(g.frames), "--twin", str(g.twin), "--registration", str(g.registration), "-o", str(d / "s.jsonl"), "--quiet"],
    "twin-build-points": lambda g, d: ["twin", "build", str(_points(d)), "-o", str(d / "t.json")],
    "check-config": lambda g, d: ["check-config", "-c", str(g.config)],
    "report": lambda g, d: ["report", str(g.recording), "-o", str(d / "r.html")],
    "twin-show": lambda g, d: ["twin", "show", str(g.twin), "--registration", str(g.registration), "-o", str(d / "t.png")],
}


def _points(d: Path) -> Path:
    p = d / "pts.csv"
    p.write_text("".join(f"{i},{0.2 * i * i},0\n" for i in range(60)))
    return p


@pytest.mark.parametrize("name", sorted(GOOD_COMMANDS))
def test_good_inputs_pass(name: str, tmp_path: Path, good: Good, capsys) -> None:
    rc, err, visible = run_cli(Invocation(GOOD_COMMANDS[name](good, tmp_path), ()), capsys)
    assert rc == 0, err
    assert "vistad: error" not in err and not visible


def test_good_mesh_loads(good: Good) -> None:
    from vistad.twin.mesh_io import load_geometry

    g = load_geometry(good.mesh)
    assert g.kind == "mesh" and g.mesh.is_watertight and g.mesh.volume > 0
