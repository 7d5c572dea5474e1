"""A test-only localizer that takes a wrong turn: the straight-line localizer of tests/core,
whose states are flagged off route (junction 0, edge 2) once s passes ``off_from_mm``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tests.core.fakes import LineLocalizer
from vistad.hookspecs import hookimpl


class WrongTurnLocalizer(LineLocalizer):
    name = "wrong_turn"

    @dataclass(frozen=True)
    class Options:
        off_from_mm: float = 40.0

    def __init__(self, options, ctx) -> None:
        super().__init__(options, ctx)
        self.off_from_mm = options.off_from_mm

    def update(self, frame_seq, t, candidates):
        st = super().update(frame_seq, t, candidates)
        if st is None or st.s_mm < self.off_from_mm:
            return st
        return dataclasses.replace(st, off_route=True, off_route_junction=0, off_route_edge=2, off_route_mm=st.s_mm - self.off_from_mm)


@hookimpl
def vistad_register_localizers():
    return [WrongTurnLocalizer]
