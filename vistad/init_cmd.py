"""``vistad init DIR``: write a runnable bench config tree to edit into a cell's config.

    DIR/vistad.toml            the simulated bench, self-contained ([daemon] base = "none")
    DIR/examples/*.toml        the other example configs
    DIR/phantoms/<name>/       twin.json, registration.json, fiducials.json per bench phantom
    DIR/out/                   recordings (vistad-<session>.jsonl) land here

Every path inside is relative to the file naming it, so the tree can be moved or copied to
/etc/vistad as a whole. The tree is assembled in a temporary folder beside DIR and renamed
into place: DIR never holds half a tree.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import tempfile
from pathlib import Path

from vistad.config import builtin_etc
from vistad.errors import InputError


def register(subparsers) -> None:
    p = subparsers.add_parser("init", help="write a runnable bench config tree (vistad.toml, examples, phantoms) into DIR")
    p.add_argument("dir", type=Path, metavar="DIR")
    p.add_argument("--force", action="store_true", help="replace DIR's vistad.toml, examples/ and phantoms/ when present")
    p.set_defaults(func=cmd_init)


def _rewrite(text: str, replacements: dict[str, str]) -> str:
    for key, value in replacements.items():
        text, n = re.subn(rf'(?m)^({re.escape(key)}\s*=\s*)"[^"]*"', rf'\g<1>"{value}"', text, count=1)
        if n != 1:
            raise RuntimeError(f"vistad init: the built-in bench has no '{key} = \"...\"' line to rewrite")
    return text


def write_tree(target: Path, force: bool = False) -> list[Path]:
    """Write the tree into ``target``; returns the files written (relative to target)."""
    etc = builtin_etc()
    target = target.expanduser()
    if target.exists() and not target.is_dir():
        raise InputError(f"{target}: exists and is not a directory; expected a new or existing folder for the config tree")
    if (target / "vistad.toml").exists() and not force:
        raise InputError(f"{target / 'vistad.toml'}: exists; use --force to replace the tree, or choose another DIR")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}-init-", dir=target.parent))
    try:
        text = (etc / "vistad.toml").read_text(encoding="utf-8")
        text = _rewrite(text, {"path": "out/vistad-{session}.jsonl", "token_file": "api.token"})
        text = text.replace("[daemon]\n", '[daemon]\nbase = "none"                  # this file is complete: no built-in layer under it\n', 1)
        (tmp / "vistad.toml").write_text(text, encoding="utf-8")
        shutil.copytree(etc / "phantoms", tmp / "phantoms")
        ex = tmp / "examples"
        ex.mkdir()
        for f in sorted((etc / "examples").glob("*.toml")):
            # examples name ../phantoms and ../../out: the same layout here
            t = f.read_text(encoding="utf-8").replace("../../out/", "../out/")
            (ex / f.name).write_text(t, encoding="utf-8")
        (tmp / "out").mkdir()
        written = sorted(p.relative_to(tmp) for p in tmp.rglob("*") if p.is_file())
        target.mkdir(exist_ok=True)
        for name in ("vistad.toml", "phantoms", "examples", "out"):
            dst = target / name
            if dst.exists() and name != "out":
                (shutil.rmtree if dst.is_dir() else os.unlink)(dst)
            if not dst.exists():
                os.replace(tmp / name, dst)
        return written
    except OSError as e:
        raise InputError(f"{target}: cannot write the config tree ({e.strerror or e})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def cmd_init(args: argparse.Namespace) -> int:
    written = write_tree(args.dir, force=args.force)
    print(f"vistad: wrote {len(written)} files to {args.dir}/ — try: vistad check-config -c {args.dir}/vistad.toml && vistad run -c {args.dir}/vistad.toml")
    return 0
