"""The ``vistad`` command line.

Every user mistake (InputError/ConfigError) is printed as one line ``vistad: error: ...`` with
exit code 2, never a traceback. Subcommands of other areas live in their own modules, each
exposing ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from pathlib import Path

from vistad import __version__
from vistad.errors import InputError

# (module, attribute) pairs whose register(subparsers) adds top-level commands
COMMAND_MODULES: tuple[str, ...] = (
    "vistad.twin.commands",        # twin build / twin show
    "vistad.twin.register_cmd",    # register
    "vistad.replay",               # replay
    "vistad.sim.commands",         # sim render / phantom / robot
    "vistad.sweep.commands",       # sweep (needs the [sweep] extra only when run)
)
OPTIONAL_COMMAND_MODULES: tuple[str, ...] = (
    "vistad.detector.commands",    # detector dataset / train (needs the [train] extra only when run)
    "vistad.report",               # report
)

CONFIG_ENV = "VISTAD_CONFIG"


def default_config_path() -> Path:
    """-c absent: $VISTAD_CONFIG, then /etc/vistad/vistad.toml (installed service), then the
    embedded simulated bench (etc/vistad.toml beside the package)."""
    env = os.environ.get(CONFIG_ENV)
    if env:
        return Path(env)
    system = Path("/etc/vistad/vistad.toml")
    if system.exists():
        return system
    return Path(__file__).resolve().parent.parent / "etc" / "vistad.toml"


def _add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("-c", "--config", type=Path, default=None, help="config file (default: $VISTAD_CONFIG, /etc/vistad/vistad.toml, or the embedded simulated bench)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vistad", description="Fluoroscopy-guided navigation of magnetic microrobots (VISTA).")
    parser.add_argument("--version", action="version", version=f"vistad {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run the controller daemon (default config: the simulated bench)")
    _add_config_arg(p)
    p.add_argument("--summary", type=Path, default=None, help="write the run summary JSON here")
    p.add_argument("--log-format", choices=("auto", "json", "console"), default=None)
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config without starting anything; print the effective config")
    _add_config_arg(p)
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser("plugins", help="list every registered plugin (kind, name, origin, version)")
    _add_config_arg(p)
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-autoload", action="store_true", help="do not load entry-point plugins")
    p.set_defaults(func=cmd_plugins)

    for modname in COMMAND_MODULES:
        importlib.import_module(modname).register(sub)
    for modname in OPTIONAL_COMMAND_MODULES:
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name and modname.startswith(e.name):
                continue
            raise
        mod.register(sub)
    return parser


def cmd_run(args: argparse.Namespace) -> int:
    from vistad import logging as vlog
    from vistad.config import load_config
    from vistad.loop.daemon import run

    path = args.config or default_config_path()
    cfg = load_config(path)
    vlog.configure(args.log_level or cfg.daemon.log_level, args.log_format or cfg.daemon.log_format)
    return run(cfg, summary_path=args.summary)


def cmd_check_config(args: argparse.Namespace) -> int:
    from vistad.config import dump_toml, load_config

    path = args.config or default_config_path()
    cfg = load_config(path)
    # the files it names must exist and parse, too
    if cfg.navigation.twin:
        from vistad.twin.model import Twin

        Twin.load(cfg.resolve(cfg.navigation.twin))
    if cfg.navigation.registration:
        from vistad.twin.projection import load_registration

        load_registration(cfg.resolve(cfg.navigation.registration))
    print(f"# {path}: OK")
    print(dump_toml(cfg.effective()))
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    from vistad.registry import Catalogue, make_plugin_manager

    cat = Catalogue(make_plugin_manager(autoload=not args.no_autoload))
    rows = [(i.kind, i.name, i.origin, i.version, i.summary()) for i in cat.all()]
    if args.json:
        print(json.dumps([dict(zip(("kind", "name", "origin", "version", "summary"), r)) for r in rows], indent=1))
        return 0
    w = [max(len(r[k]) for r in rows) if rows else 4 for k in range(4)]
    print(f"{'KIND':<{w[0]}}  {'NAME':<{w[1]}}  {'ORIGIN':<{w[2]}}  {'VERSION':<{w[3]}}  SUMMARY")
    for r in rows:
        print(f"{r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]:<{w[2]}}  {r[3]:<{w[3]}}  {r[4]}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from vistad import logging as vlog

    parser = build_parser()
    args = parser.parse_args(argv)
    # tools log warnings and errors to stderr; `vistad run` sets its own level from the config
    vlog.configure("warning", "auto")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"vistad: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vistad: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
