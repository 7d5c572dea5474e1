"""The ``[[faults]]`` config array: faults to inject on the simulated bench (never on a real cell).

    [[faults]]
    at_s = 15.0          # seconds after navigation starts
    stage = "detector"   # source | detector | localizer | actuation | output | worker
    kind = "hang"        # hang | slow | raise | nan | garbage | backwards | kill
    duration_s = 6.0     # how long it lasts (a kill is instantaneous)
    # factor = 3.0       # slow: each call takes factor x the frame budget
    # output = "recording"   # stage = "output": which output (also stage = "output.recording")

Parsed and validated here (one line per mistake, naming the key); the wrappers that inject them
are in :mod:`vistad.faults.inject`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from vistad.errors import ConfigError

KINDS_BY_STAGE: dict[str, tuple[str, ...]] = {
    "source": ("hang", "slow", "raise", "nan", "garbage", "backwards"),
    "detector": ("hang", "slow", "raise", "nan", "garbage", "kill"),
    "localizer": ("hang", "slow", "raise", "nan", "garbage"),
    "actuation": ("hang", "slow", "raise", "nan", "garbage"),
    "output": ("hang", "slow", "raise"),
    "worker": ("hang", "kill"),
}
SIMULATED_SOURCES = ("sim",)  # the built-in simulated C-arm


@dataclass(frozen=True)
class FaultSpec:
    at_s: float
    stage: str
    kind: str
    duration_s: float = 0.0
    factor: float = 3.0
    output: str | None = None

    @property
    def label(self) -> str:
        where = f"output.{self.output}" if self.stage == "output" else self.stage
        return f"{where}/{self.kind}"

    def active(self, t_nav_s: float) -> bool:
        """True ``t_nav_s`` seconds after navigation started."""
        return self.at_s <= t_nav_s < self.at_s + max(self.duration_s, 1e-9)


def parse_faults(raw: Any, file: str, *, source: Any, outputs: list[str], detector_executor: str) -> list[FaultSpec]:
    """The validated ``[[faults]]`` entries. ``source`` is the selected source's PluginInfo:
    faults are refused unless it is the built-in simulated one (so no real cell can load them)."""
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(x, dict) for x in raw):
        raise ConfigError(f"{file}: 'faults' must be an array of tables ([[faults]]), got {raw!r}")
    if not raw:
        return []
    from vistad.protocols import capability

    simulated = (source.name in SIMULATED_SOURCES and source.origin == "builtin") or capability(source.cls, "source", "simulated") is True
    if not simulated:
        raise ConfigError(f"{file}: [[faults]] is accepted only with the simulated source ([source] use = \"sim\"), not [source] use = {source.name!r}; remove the [[faults]] tables")
    out = []
    for n, t in enumerate(raw, 1):
        where = f"{file}: [[faults]] #{n}"
        unknown = set(t) - {"at_s", "stage", "kind", "duration_s", "factor", "output"}
        if unknown:
            raise ConfigError(f"{where}: key '{sorted(unknown)[0]}' is unknown; expected at_s, stage, kind, duration_s, factor, output")
        stage = t.get("stage")
        output = t.get("output")
        if isinstance(stage, str) and stage.startswith("output."):
            stage, output = "output", stage.split(".", 1)[1]
        if stage not in KINDS_BY_STAGE:
            raise ConfigError(f"{where}: stage = {stage!r}: expected one of {', '.join(KINDS_BY_STAGE)}")
        kind = t.get("kind")
        if kind not in KINDS_BY_STAGE[stage]:
            raise ConfigError(f"{where}: kind = {kind!r} for stage {stage!r}: expected one of {', '.join(KINDS_BY_STAGE[stage])}")
        nums = {}
        for key, default, lo in (("at_s", None, 0.0), ("duration_s", 0.0, 0.0), ("factor", 3.0, 1.0)):
            v = t.get(key, default)
            if v is None:
                raise ConfigError(f"{where}: {key} is required (seconds after navigation starts)")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < lo:
                raise ConfigError(f"{where}: {key} = {v!r}: expected a finite number >= {lo:g}")
            nums[key] = float(v)
        if stage == "output":
            if output not in outputs:
                raise ConfigError(f"{where}: output = {output!r}: expected the name of a used output ({', '.join(outputs)})")
        elif output is not None:
            raise ConfigError(f"{where}: output = {output!r} is only for stage = \"output\"")
        if (stage == "worker" or kind == "kill") and detector_executor != "process":
            raise ConfigError(f"{where}: stage {stage!r} kind {kind!r} needs the detector in a worker process; set [daemon] detector_executor = \"process\"")
        if kind != "kill" and nums["duration_s"] <= 0.0:
            raise ConfigError(f"{where}: duration_s = {nums['duration_s']:g}: expected > 0 for kind {kind!r}")
        out.append(FaultSpec(nums["at_s"], stage, kind, nums["duration_s"], nums["factor"], output))
    return out
