"""The simulated C-arm frame source (``[source] use = "sim"``).

Renders fluoroscopy of a phantom (vistad.sim.phantoms) through the TRUE C-arm
(:func:`vistad.sim.carm.default_carm_for`: top-down, 0.2 mm/px), with the robot at arc length s
from either a scripted trajectory (``trajectory = "forward-back"``) or the closed-loop bench
physics (``trajectory = "bench"``: ``vistad.sim.world.get_world(ctx).advance_to(t)``, whose
``phantom`` then replaces the ``phantom`` option).

On a vessel tree (``[sim] phantom = "tree"``, #17) the world's ``phantom`` is the robot's current
inlet-to-leaf path and changes when the robot passes a junction. The C-arm is fixed: the scene
(lumen, framing, fiducials) is the whole tree (:meth:`~vistad.sim.phantoms.TreePhantom.scene_phantom`),
built once, and the robot is drawn on the path the world had when it was advanced to the pulse
(:class:`RobotOnPath`), so a wrong turn is imaged in the branch the robot took.

Pulses are scheduled every 1/fps s on the injected clock from the first frame. ``pace =
"realtime"`` sleeps on ``ctx.clock`` until each pulse (``t_acquired = ctx.clock.now()``);
``pace = "fast"`` does not wait and stamps each frame with its scheduled pulse time (for
offline runs; with a virtual clock the two agree). When the consumer falls more than one pulse
behind in real time, the missed slots are skipped (not fired, no dose).

With an imaging policy (``[imaging] use = "adaptive"``) the source accepts pulse requests: at
each opportunity it asks the policy's gate (``set_pulse_gate``) and a skipped opportunity fires
nothing (no dose, no frame, counted in ``pulses_skipped``), as a C-arm whose exposure is gated
per pulse by an external trigger.

Every fired pulse counts toward the dose (``dose_mgy``, PHYSICS 3.3) and beam-on time
(``xray_on_time_s`` = pulses / fps); a pulse lost to ``drop_rate`` (and, with ``burst``,
Gilbert-Elliott bursts) is fired but not delivered. ``Frame.seq`` numbers the fired pulses
from 0, so lost pulses leave gaps. Rendering runs on a single-thread executor owned by this
source, never on the event loop. ``Frame.truth`` carries the renderer's truth dict (s_mm,
position_mm, pixel, visible, bbox_px, distractors) plus ``frame``, ``t`` and ``dose_mgy`` (the
cumulative dose with this pulse).
"""

from __future__ import annotations

import asyncio
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, ClassVar

import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.protocols import PluginContext, PulseGate
from vistad.sim.carm import CArmRenderer, RenderOptions, default_carm_for, default_fiducials_mm, dose_per_frame_ugy
from vistad.sim.phantoms import PHANTOMS, Phantom, TreePhantom, get_phantom
from vistad.sim.trajectory import FrameDropper, Trajectory, make_trajectory
from vistad.types import Frame

log = structlog.get_logger(__name__)

WORLD_KEY = "sim.world"


class RobotOnPath:
    """The renderer's phantom on a vessel tree: the static scene (``sample``, the lumen radius:
    what the renderer images and frames once) is the whole tree; the robot's geometry
    (``length_mm``, ``point_at``, ``tangent_at``) is on ``path``, the world's current path,
    which the source sets on the loop after each ``advance_to`` (before the render it serves)."""

    def __init__(self, tree: TreePhantom, path: Phantom) -> None:
        self.scene = tree.scene_phantom()
        self.name = self.scene.name
        self.lumen_radius_mm = self.scene.lumen_radius_mm
        self.path = path

    def sample(self, step_mm: float = 0.25) -> np.ndarray:
        return self.scene.sample(step_mm)

    @property
    def length_mm(self) -> float:
        return self.path.length_mm

    def point_at(self, s_mm: Any) -> np.ndarray:
        return self.path.point_at(s_mm)

    def tangent_at(self, s_mm: Any) -> np.ndarray:
        return self.path.tangent_at(s_mm)


class SimCArmSource:
    """Simulated single-plane fluoroscopy of a phantom with the robot inside (image: uint8,
    radiopaque dark, twin frame = phantom frame, times on the injected clock)."""

    name = "sim"
    kind = "source"
    accepts_pulse_requests: ClassVar[bool] = True

    @dataclass(frozen=True)
    class Options:
        phantom: str = field(default="helix", metadata={"choices": tuple(sorted(PHANTOMS)), "help": "phantom to image (bench mode: the world's)"})
        fps: float = field(default=15.0, metadata={"min": 0.5, "max": 60.0, "help": "pulse rate (frames per second)"})
        image_size: tuple[int, ...] = field(default=(1024, 1024), metadata={"help": "[width, height] px"})
        seed: int = field(default=0, metadata={"help": "scene, noise and drop seed"})
        dose_ugy_per_frame: float | None = field(default=None, metadata={"min": 0.0, "help": "reference air kerma per pulse; default D15 (15/fps)^0.25"})
        drop_rate: float = field(default=0.0, metadata={"min": 0.0, "max": 0.9, "help": "fraction of fired frames not delivered"})
        burst: bool = field(default=False, metadata={"help": "add Gilbert-Elliott burst losses"})
        distractor: bool = field(default=False, metadata={"help": "a guidewire and a robot-sized dark object present for some frames"})
        fiducials: bool = field(default=False, metadata={"help": "show eight radiopaque fiducial spheres"})
        trajectory: str = field(default="forward-back", metadata={"choices": ("forward-back", "bench"), "help": "scripted motion or the closed-loop bench"})
        pace: str = field(default="realtime", metadata={"choices": ("realtime", "fast"), "help": "sleep until each pulse, or as fast as consumed"})
        speed_mm_s: float = field(default=8.0, metadata={"min": 0.1, "help": "scripted trajectory speed"})
        flicker: float = field(default=0.0, metadata={"min": 0.0, "max": 0.5, "help": "relative s.d. of the exposure per frame"})
        max_frames: int = field(default=0, metadata={"min": 0, "help": "stop after this many pulses (0: at the trajectory's end)"})
        render_thread: bool = field(default=True, metadata={"help": "render on the source's own thread (false: on the loop, only for deterministic virtual-time tests)"})
        render_ahead: bool = field(default=True, metadata={"help": "prepare the robot-free part of the next frame (noise + static signal) on a helper thread while the loop works; the same frames"})

    def __init__(self, options: "SimCArmSource.Options", ctx: PluginContext) -> None:
        self.options = opt = options
        self.ctx = ctx
        size = tuple(opt.image_size)
        if len(size) != 2 or not all(isinstance(x, int) and x >= 16 for x in size):
            raise InputError(f"[source.sim] image_size = {list(size)!r}, expected [width, height] of two integers >= 16")
        if not (math.isfinite(opt.fps) and opt.fps > 0):
            raise InputError(f"[source.sim] fps = {opt.fps!r}, expected a positive number")
        proj = ctx.projection
        if proj is not None and tuple(proj.image_size) != size:
            raise InputError(
                f"[source.sim] image_size = {list(size)} differs from the registration's image_size {list(proj.image_size)}; "
                "expected the same image size"
            )
        self.image_size = (int(size[0]), int(size[1]))
        self.dose_per_frame_ugy = float(opt.dose_ugy_per_frame) if opt.dose_ugy_per_frame is not None else dose_per_frame_ugy(opt.fps)
        self.frames_fired = 0
        self.frames_dropped = 0
        self.pulses_skipped = 0
        self._gate: PulseGate | None = None
        self.xray_on_time_s = 0.0
        self.dose_mgy = 0.0
        self.renderer: CArmRenderer | None = None
        self._dropper = FrameDropper(opt.drop_rate, opt.burst, seed=opt.seed)
        if opt.render_thread:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-carm")
        else:
            from vistad.executors import InlineExecutor

            self._executor = InlineExecutor()
        self._closed = False

    def set_pulse_gate(self, gate: PulseGate | None) -> None:
        """Ask ``gate(t)`` before each pulse; None fires every opportunity."""
        self._gate = gate

    # -- helpers ---------------------------------------------------------------------------
    def _world(self) -> Any:
        world = self.ctx.shared.get(WORLD_KEY)
        if world is None:
            from vistad.sim.world import get_world  # the bench physics; only needed in bench mode

            world = get_world(self.ctx)
        return world

    def _make_renderer(self, phantom: Any) -> CArmRenderer:
        opt = self.options
        scene = phantom.scene if isinstance(phantom, RobotOnPath) else phantom   # the whole tree frames a tree
        projection = default_carm_for(scene, self.image_size)
        fid = tuple(map(tuple, default_fiducials_mm(scene))) if opt.fiducials else ()
        return CArmRenderer(projection, phantom, RenderOptions(
            seed=opt.seed,
            dose_ugy_per_frame=self.dose_per_frame_ugy,
            fiducials_mm=fid,
            wire=opt.distractor,
            blob_distractor=opt.distractor,
            flicker=opt.flicker,
        ))

    def _fire(self) -> None:
        self.frames_fired += 1
        self.xray_on_time_s = self.frames_fired / self.options.fps
        self.dose_mgy += self.dose_per_frame_ugy / 1000.0

    # -- FrameSource -----------------------------------------------------------------------
    async def frames(self) -> AsyncIterator[Frame]:
        opt = self.options
        clock = self.ctx.clock
        loop = asyncio.get_running_loop()
        world = None
        trajectory: Trajectory | None = None
        view: RobotOnPath | None = None
        if opt.trajectory == "bench":
            world = self._world()
            phantom = world.phantom
            branching = getattr(world, "branching", None)   # a tree world (sim.world.World) has one
            if branching is not None:
                phantom = view = RobotOnPath(branching.tree, world.phantom)
        else:
            phantom = get_phantom(opt.phantom)
            trajectory = make_trajectory(opt.trajectory, phantom.length_mm, seed=opt.seed, speed_mm_s=opt.speed_mm_s)
        # building the static scene takes ~0.2 s: never on the loop
        self.renderer = renderer = await loop.run_in_executor(self._executor, self._make_renderer, phantom)
        period = 1.0 / opt.fps
        t0 = clock.now()
        slot = 0
        seq = 0
        log.info("sim_source_started", phantom=phantom.name, fps=opt.fps, trajectory=opt.trajectory, pace=opt.pace)
        while not self._closed:
            if opt.max_frames and seq >= opt.max_frames:
                break
            t_pulse = t0 + slot * period
            if trajectory is not None and t_pulse - t0 > trajectory.duration_s:
                break
            if world is not None and getattr(world, "done", False):
                break
            if opt.pace == "realtime":
                await clock.sleep_until(t_pulse)
                t_acq = clock.now()
                behind = int((t_acq - t_pulse) / period)
                if behind >= 1:  # the consumer was slow: those pulses never fired
                    log.debug("sim_source_behind", skipped=behind)
                    slot += behind
            else:
                t_acq = t_pulse
            slot += 1
            if self._closed:
                break
            if self._gate is not None and not self._gate(t_acq):
                self.pulses_skipped += 1
                continue
            s_mm = float(world.advance_to(t_acq)) if world is not None else float(trajectory.s_at(t_acq - t0))
            if view is not None:
                view.path = world.phantom   # the path s_mm is on (it switches at junctions)
            self._fire()
            this_seq = seq
            seq += 1
            if self._dropper.dropped():
                self.frames_dropped += 1
                continue
            rng = np.random.default_rng(np.random.SeedSequence([int(opt.seed), this_seq]))
            image, truth = await loop.run_in_executor(self._executor, renderer.render, s_mm, t_acq - t0, rng)
            if opt.render_ahead:
                # the next fired pulse is frame `seq` (a lost one: render() sees another generator)
                renderer.prefetch(np.random.default_rng(np.random.SeedSequence([int(opt.seed), seq])))
            truth["frame"] = this_seq
            truth["t"] = round(t_acq, 6)
            truth["dose_mgy"] = round(self.dose_mgy, 6)  # cumulative, this pulse included (the report's dose chart)
            yield Frame(seq=this_seq, t_acquired=t_acq, image=image, source="sim", truth=truth)
        log.info("sim_source_ended", fired=self.frames_fired, dropped=self.frames_dropped, dose_mgy=round(self.dose_mgy, 5))

    async def close(self) -> None:
        self._closed = True
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self.renderer is not None:
            self.renderer.close()


@hookimpl
def vistad_register_sources():
    return [SimCArmSource]
