"""Moved to :mod:`vistad.plugins.rotors.sim` (rotors are their own plugin kind); kept for old imports."""

from vistad.plugins.rotors.sim import SimRotor  # noqa: F401
