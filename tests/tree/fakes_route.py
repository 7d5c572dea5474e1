"""Test-only localizers that take a wrong turn: the straight-line localizer of tests/core, whose
states are flagged off route (junction 0, edge 2) once s passes ``off_from_mm``; and one whose
off-route fields lie (a plugin bug the pipeline's state check must refuse). ``route_twin`` is
the straight twin of tests/core with one route junction (0, at ``off_from_mm``, branch edge 2)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tests.core.fakes import LineLocalizer, straight_twin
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


def route_twin(junction_s_mm: float = 40.0, edge: int = 2):
    """The tests/core straight twin along +x with a route: one junction at s = junction_s_mm
    whose branch not taken (``edge``) leaves along +y."""
    tw = straight_twin()
    branch = [[junction_s_mm, float(y), 0.0] for y in range(0, 21)]
    route = {"edges": [0, 1], "junctions": [{"s_mm": junction_s_mm, "position_mm": [junction_s_mm, 0.0, 0.0], "taken_edge": 1,
                                             "other_edges": [{"edge": edge, "centerline_mm": branch}]}]}
    return dataclasses.replace(tw, route=route)


class LyingLocalizer(LineLocalizer):
    """Off route from ``off_from_mm`` with one field wrong (``lie``): "junction" (index 5 of a
    route with one junction), "edge" (edge 9, not a branch of that junction), "bool" (off_route
    the string "yes"), "mm" (off_route_mm NaN) or "silent" (off_route false with a junction)."""

    name = "lying_off_route"

    @dataclass(frozen=True)
    class Options:
        off_from_mm: float = 40.0
        lie: str = "junction"

    def __init__(self, options, ctx) -> None:
        super().__init__(options, ctx)
        self.off_from_mm, self.lie = options.off_from_mm, options.lie

    def update(self, frame_seq, t, candidates):
        st = super().update(frame_seq, t, candidates)
        if st is None or st.s_mm < self.off_from_mm:
            return st
        good = dict(off_route=True, off_route_junction=0, off_route_edge=2, off_route_mm=st.s_mm - self.off_from_mm)
        bad = {"junction": {"off_route_junction": 5}, "edge": {"off_route_edge": 9}, "bool": {"off_route": "yes"},
               "mm": {"off_route_mm": float("nan")}, "silent": {"off_route": False}}[self.lie]
        return dataclasses.replace(st, **{**good, **bad})


@hookimpl
def vistad_register_localizers():
    return [WrongTurnLocalizer, LyingLocalizer]
