"""Branch choice at a junction of a tree phantom: which way the simulated EndoBot goes.

In a lumen the robot's axis is locked to the vessel tangent (PHYSICS.md 1.3: at most ~3 deg of
tilt). At a bifurcation the lumen opens over about a diameter and the axis is free to follow
the field: a helical robot driven by a rotating field advances along the field's rotation axis
(signed by the spin sense and the chirality), while its momentum and the wall keep it near its
incoming heading. The model [E]:

    d = normalize(w * d_field + (1 - w) * heading)        d_field = sense * chirality * omega_h
    P(branch b) ∝ exp(cos(d, t_b) / tau)                   t_b: branch b's tangent at the junction

with ``alignment_weight`` w (default 0.7) and ``temperature`` tau (default 0.05: a branch 10 deg
better aligned is ~3x more likely, 25 deg better ~100x). With the field axis on the route's
branch the robot takes it; with the axis on the parent's tangent (no re-aiming before the
junction) the branches are about equally likely: wrong turns happen, as on a real bench.

:class:`BranchedPath` keeps the robot's current path through the tree (a linear
:class:`~vistad.sim.phantoms.Phantom` from the inlet to a leaf, as the world and the C-arm need)
and switches it when the robot passes a junction forward; paths share their prefix exactly (the
concatenated branch curves), so arc length s stays valid across a switch. Backward through a
junction the parent is unique: nothing to choose.

Frames: twin (phantom) frame, mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import structlog

from vistad.sim.phantoms import Phantom, TreePhantom

log = structlog.get_logger(__name__)

ALIGNMENT_WEIGHT = 0.7
TEMPERATURE = 0.05


def choice_probabilities(field_direction: Sequence[float] | None, heading: Sequence[float], branch_tangents: Sequence[Sequence[float]],
                         *, alignment_weight: float = ALIGNMENT_WEIGHT, temperature: float = TEMPERATURE) -> np.ndarray:
    """P(branch) for each branch tangent (see the module doc). ``field_direction``: the signed
    direction the field pushes the robot (None or zero: no field, the heading alone decides)."""
    h = _unit(heading)
    d = h
    if field_direction is not None and np.linalg.norm(field_direction) > 1e-9:
        f = _unit(field_direction)
        d = alignment_weight * f + (1.0 - alignment_weight) * h
        d = _unit(d) if np.linalg.norm(d) > 1e-9 else h
    c = np.array([float(np.dot(d, _unit(t))) for t in branch_tangents])
    z = (c - c.max()) / max(temperature, 1e-6)
    p = np.exp(z)
    return p / p.sum()


class BranchedPath:
    """The robot's current inlet-to-leaf path through a tree phantom, chosen at junctions."""

    def __init__(self, tree: TreePhantom, seed: int = 0, *, alignment_weight: float = ALIGNMENT_WEIGHT,
                 temperature: float = TEMPERATURE) -> None:
        self.tree = tree
        self.alignment_weight = float(alignment_weight)
        self.temperature = float(temperature)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB7A]))
        self._paths: dict[str, Phantom] = {}
        self._ahead: dict[str, list[tuple[float, str]]] = {}   # leaf -> junctions_ahead (computed once per leaf)
        self.leaf = self._deepest_leaf(tree.inlet)
        self.choices: list[dict] = []   # one per junction passed forward: s, junction, branch, probabilities

    @property
    def phantom(self) -> Phantom:
        return self._path(self.leaf)

    def junctions_ahead(self) -> list[tuple[float, str]]:
        """(s_mm, junction name) of the junctions on the current path, in order.

        Cached per leaf: the world asks at every physics step, and each ``b.phantom()`` is a new
        Phantom whose arc-length table (20001 points) is rebuilt on first use; uncached this
        was ~64 % of a tree bench run's CPU (cProfile, bench/tree.py leaf 3 seed 0)."""
        out = self._ahead.get(self.leaf)
        if out is None:
            out, s = [], 0.0
            for b in self.tree.path_to(self.leaf)[:-1]:
                s += b.phantom().length_mm
                out.append((s, b.end))
            self._ahead[self.leaf] = out
        return list(out)

    def cross(self, s_prev: float, s: float, field_direction: Sequence[float] | None, heading: Sequence[float]) -> bool:
        """The robot moved from ``s_prev`` to ``s`` along the current path: at a junction passed
        forward, choose the branch; True when the path changed."""
        if s <= s_prev:
            return False
        for s_j, name in self.junctions_ahead():
            if s_prev < s_j <= s:
                kids = [b for b in self.tree.branches if b.start == name]
                tangents = [b.phantom().tangent_at(0.0) for b in kids]
                p = choice_probabilities(field_direction, heading, tangents, alignment_weight=self.alignment_weight,
                                         temperature=self.temperature)
                k = int(self._rng.choice(len(kids), p=p))
                leaf = self._deepest_leaf(kids[k].end)
                self.choices.append({"s_mm": round(s_j, 3), "junction": name, "branch": kids[k].name,
                                     "p": {b.name: round(float(q), 4) for b, q in zip(kids, p)}})
                log.info("sim_branch_choice", junction=name, branch=kids[k].name, s_mm=round(s_j, 3),
                         p={b.name: round(float(q), 3) for b, q in zip(kids, p)})
                changed = leaf != self.leaf
                self.leaf = leaf
                return changed  # one junction per step (steps are far shorter than any branch)
        return False

    def _path(self, leaf: str) -> Phantom:
        if leaf not in self._paths:
            self._paths[leaf] = self.tree.path_phantom(leaf)
        return self._paths[leaf]

    def _deepest_leaf(self, node: str) -> str:
        """The leaf farthest from ``node`` below it (the path continues there until the next choice)."""
        best, best_len = node, -1.0
        stack = [(node, 0.0)]
        while stack:
            n, d = stack.pop()
            kids = [b for b in self.tree.branches if b.start == n]
            if not kids and d > best_len:
                best, best_len = n, d
            for b in kids:
                stack.append((b.end, d + b.phantom().length_mm))
        return best


def _unit(v: Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(a))
    return a / n if n > 0 and math.isfinite(n) else a
