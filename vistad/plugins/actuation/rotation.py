"""The paper's event-driven rotation strategy (VISTA steps 6-7).

A new :class:`~vistad.types.MagnetCommand` is issued only when the robot's milestone index
changes (and on the operator requests of :mod:`vistad.plugins.actuation.base`). For milestone i
the magnet goes to the twin's actuator milestone i (position and spin axis, twin frame) and the
field at the robot rotates about the milestone tangent t_i (``field_axis``), in the ``sense``
toward the current goal, at ``frequency_hz``. Between index changes the axis is held constant:
the small mismatch to the true tangent costs a few percent of torque (the spacing rule), while
re-aiming every frame trips the arm's safety limits (the ``continuous`` baseline shows why).

Travel: to the last milestone, then (``return_to_start``) back to the first; ``done`` when the
final goal is reached, with one last command that stops rotation.
"""

from __future__ import annotations

from dataclasses import dataclass

from vistad.hookspecs import hookimpl
from vistad.plugins.actuation.base import ActuationOptions, EventActuation


class RotationActuation(EventActuation):
    """Event-driven rotating field about the milestone tangent t_i (the VISTA rule)."""

    name = "rotation"
    kind = "actuation"

    @dataclass(frozen=True)
    class Options(ActuationOptions):
        """The ``[actuation.rotation]`` table: the shared actuation options."""


@hookimpl
def vistad_register_actuations():
    return [RotationActuation]
