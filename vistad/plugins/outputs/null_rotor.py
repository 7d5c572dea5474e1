"""Moved to :mod:`vistad.plugins.rotors.null` (rotors are their own plugin kind); kept for old imports."""

from vistad.plugins.rotors.null import NullRotor, SpinProfile  # noqa: F401
