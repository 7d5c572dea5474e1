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
import typing
from pathlib import Path

from vistad import __version__
from vistad.errors import InputError

# (module, attribute) pairs whose register(subparsers) adds top-level commands
COMMAND_MODULES: tuple[str, ...] = (
    "vistad.twin.commands",        # twin build / twin show
    "vistad.twin.register_cmd",    # register
    "vistad.replay",               # replay
    "vistad.sim.commands",         # sim render / phantom / robot
    "vistad.cell.commands",        # cell calibrate / touch / check
    "vistad.ctl",                  # ctl (a client of the control API)
    "vistad.init_cmd",             # init DIR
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
    from vistad.config import builtin_bench

    return builtin_bench()


def _add_config_arg(p: argparse.ArgumentParser, layered: bool = False) -> None:
    if not layered:
        p.add_argument("-c", "--config", type=Path, default=None, help="config file (default: $VISTAD_CONFIG, /etc/vistad/vistad.toml, or the embedded simulated bench)")
        return
    p.add_argument("-c", "--config", type=Path, action="append", default=None, metavar="CONFIG",
                   help="config file; repeat to layer (-c base.toml -c site.toml: later wins) over the built-in "
                        "simulated bench ([daemon] base = \"none\" drops it). Default: $VISTAD_CONFIG, "
                        "/etc/vistad/vistad.toml, or the bench alone")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one option (TOML value; repeatable; applied after every -c)")


def load_cli_config(args: argparse.Namespace):
    """The layered config of ``run``/``check-config``: the bench base, each -c, each --set."""
    from vistad.config import load_layered

    files = list(args.config or [])
    if not files:
        default = default_config_path()
        files = [default]
    return load_layered(files, list(getattr(args, "sets", []) or []))


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line error (``vistad: error: ...``, exit 2) instead of
    the usage block plus ``PROG: error:``; subcommand parsers are of this class too."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"vistad: error: {self.prog}: {' '.join(message.split())} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vistad", description="Fluoroscopy-guided navigation of magnetic microrobots (VISTA).")
    parser.add_argument("--version", action="version", version=f"vistad {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run the controller daemon (default config: the simulated bench)")
    _add_config_arg(p, layered=True)
    p.add_argument("--summary", type=Path, default=None, help="write the run summary JSON here")
    p.add_argument("--log-format", choices=("auto", "json", "console"), default=None)
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    p.add_argument("--verbose", action="store_true", help="on a terminal, show info events above the live panel too")
    p.add_argument("--log-file", type=Path, default=None, help="with the live panel: every event as a JSON line in this file")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config and build every plugin without starting hardware; print the effective config")
    _add_config_arg(p, layered=True)
    p.add_argument("--explain", action="store_true", help="every option with its help, unit, default and whether this config changed it")
    p.add_argument("--no-build", action="store_true", help="validate only (do not construct the plugins or time the detector)")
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

    from vistad.checks import config_warnings

    cfg = load_cli_config(args)
    # the summary is written when the run ends: a path that cannot become a file is refused now,
    # not after a whole navigation
    summary = args.summary or (cfg.resolve(cfg.daemon.summary) if cfg.daemon.summary else None)
    if summary is not None:
        from vistad.jsonio import check_output_path

        check_output_path(summary, "run summary")
    from vistad.panel import PanelService, wants_panel

    level = args.log_level or cfg.daemon.log_level
    fmt = args.log_format or cfg.daemon.log_format
    panel = None
    if wants_panel(fmt, sys.stderr):
        # on a terminal: the live panel, warnings and errors above it, info events in --log-file
        panel = PanelService.for_terminal(level=level, verbose=bool(getattr(args, "verbose", False)), log_file=getattr(args, "log_file", None))
    else:
        vlog.configure(level, fmt)
    import structlog

    log = structlog.get_logger("vistad.cli")
    for w in config_warnings(cfg):
        log.warning("config_warning", warning=w)
    from vistad.checks import DetectorLatencyWatch
    from vistad.loop.run import SETUP_HOOKS

    def watch_detector(d) -> None:  # the measured latency of this run's detector, once, as a warning
        d.status_hooks.append(DetectorLatencyWatch(d))

    SETUP_HOOKS.append(watch_detector)
    try:
        return run(cfg, summary_path=args.summary, panel=panel)
    finally:
        SETUP_HOOKS.remove(watch_detector)


def cmd_check_config(args: argparse.Namespace) -> int:
    from vistad.checks import build_plugins, config_warnings, detector_latency_warning, measure_detector
    from vistad.config import dump_toml

    cfg = load_cli_config(args)
    warnings = config_warnings(cfg)
    built = None
    if not args.no_build:
        # what `vistad run` would report: every plugin constructed (files, models), nothing started
        built = build_plugins(cfg)
        det = built.plugins[f"detector.{cfg.selection('detector').name}"]
        w = detector_latency_warning(cfg, measure_detector(det, built.ctx))
        if w:
            warnings.append(w)
    layers = " + ".join(cfg.layers)
    if args.explain:
        from vistad.config_explain import explain

        print(explain(cfg))
    else:
        print(f"# {layers}: OK" + ("" if built is None else f" ({len(built.plugins)} plugins built)"))
        print(dump_toml(cfg.effective()))
    for w in warnings:
        print(f"vistad: warning: {w}", file=sys.stderr)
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
