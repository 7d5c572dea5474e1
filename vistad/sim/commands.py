"""``vistad sim ...``: the simulated bench's own tools (render sequences, write phantom meshes,
run the robot-controller emulator standalone)."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="simulated bench tools: render, phantom, robot")
    sim_sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    from vistad.sim import render_cmd, robot_cmd

    render_cmd.register(sim_sub)
    robot_cmd.register(sim_sub)
