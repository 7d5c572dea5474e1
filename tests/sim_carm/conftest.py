"""Shared fixtures for the simulated C-arm tests: twins built from phantoms, plugin contexts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.protocols import PluginContext
from vistad.sim.phantoms import Phantom, get_phantom
from vistad.twin.model import Twin, milestone_tangents


def twin_from_phantom(phantom: Phantom, spacing_mm: float = 5.0) -> Twin:
    """A twin straight from the analytic centreline (stands in for `vistad twin build`)."""
    n = int(np.ceil(phantom.length_mm / spacing_mm)) + 1
    ms = np.linspace(0.0, phantom.length_mm, n)
    m = phantom.point_at(ms)
    return Twin(
        centerline_mm=phantom.sample(0.5),
        milestones_mm=m,
        milestone_s_mm=ms,
        tangents=milestone_tangents(m),
        spacing_mm=float(ms[1] - ms[0]),
        provenance={"test": True},
        lumen_radius_mm=phantom.lumen_radius_mm,
    )


@pytest.fixture
def twin_file(tmp_path):
    def make(name: str = "straight", provenance: dict | None = None):
        twin = twin_from_phantom(get_phantom(name))
        if provenance is not None:
            twin = dataclasses.replace(twin, provenance=provenance)
        path = tmp_path / f"{name}.twin.json"
        twin.save(path)
        return path

    return make


@pytest.fixture
def make_ctx():
    def make(clock=None, projection=None, shared=None):
        faults: list = []
        ctx = PluginContext(clock=clock or ManualClock(), bus=Bus(), report_fault=faults.append,
                            projection=projection, shared=shared or {})
        ctx.faults = faults  # type: ignore[attr-defined]
        return ctx

    return make
