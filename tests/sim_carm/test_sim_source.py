"""The "sim" frame source plugin: pacing, seq/t, drops and dose, bench mode, cleanup."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vistad.clock import ManualClock
from vistad.errors import InputError
from vistad.plugins.sources.sim_carm import SimCArmSource, vistad_register_sources
from vistad.protocols import FrameSource
from vistad.sim.carm import default_carm_for, dose_per_frame_ugy
from vistad.sim.phantoms import get_phantom

SMALL = (128, 128)


class StepClock(ManualClock):
    """A ManualClock that remembers the deadline its sleeper waits for (to step exactly to it)."""

    def __init__(self, start_s: float = 0.0) -> None:
        super().__init__(start_s)
        self.waiting: float | None = None

    async def sleep_until(self, deadline_s: float) -> None:
        self.waiting = deadline_s
        try:
            await super().sleep_until(deadline_s)
        finally:
            self.waiting = None


async def collect(src: SimCArmSource, limit: int = 10_000) -> list:
    out = []
    async for f in src.frames():
        out.append(f)
        if len(out) >= limit:
            break
    return out


def test_plugin_shape():
    assert vistad_register_sources() == [SimCArmSource]
    assert SimCArmSource.name == "sim" and SimCArmSource.kind == "source"
    opt = SimCArmSource.Options()
    assert (opt.phantom, opt.fps, opt.trajectory, opt.pace) == ("helix", 15.0, "forward-back", "realtime")


async def test_fast_pace_yields_increasing_seq_and_scheduled_times(make_ctx):
    clock = ManualClock(50.0)
    src = SimCArmSource(SimCArmSource.Options(pace="fast", fps=15.0, max_frames=20, image_size=SMALL, phantom="straight"), make_ctx(clock))
    assert isinstance(src, FrameSource)
    frames = await collect(src)
    await src.close()
    assert [f.seq for f in frames] == list(range(20))
    assert np.allclose([f.t_acquired for f in frames], 50.0 + np.arange(20) / 15.0)
    assert clock.now() == 50.0                      # fast pace never waited on the clock
    f = frames[-1]
    assert f.image.shape == (128, 128) and f.image.dtype == np.uint8 and f.source == "sim"
    assert f.truth["frame"] == 19 and f.truth["visible"]
    # the scripted forward-back: at rest for 0.5 s, then ~8 mm/s forward
    s = np.array([fr.truth["s_mm"] for fr in frames])
    assert s[0] == 0.0 and np.all(np.diff(s) >= 0) and s[-1] == pytest.approx(8.0 * (19 / 15 - 0.5), abs=0.05)
    assert src.frames_fired == 20 and src.frames_dropped == 0
    assert src.dose_mgy == pytest.approx(20 * 0.78e-3)
    assert src.xray_on_time_s == pytest.approx(20 / 15)


async def test_realtime_pace_sleeps_on_the_injected_clock(make_ctx):
    clock = StepClock(10.0)
    src = SimCArmSource(SimCArmSource.Options(pace="realtime", fps=10.0, max_frames=6, image_size=SMALL, phantom="arc"), make_ctx(clock))
    task = asyncio.ensure_future(collect(src))
    for _ in range(100_000):
        if task.done():
            break
        if clock.waiting is not None and clock.waiting > clock.now():
            clock.advance(clock.waiting - clock.now())
        await asyncio.sleep(0.001)
    frames = task.result()
    await src.close()
    assert [f.seq for f in frames] == list(range(6))
    assert np.allclose([f.t_acquired for f in frames], 10.0 + np.arange(6) / 10.0)


async def test_drop_rate_is_honoured_and_dropped_frames_cost_dose(make_ctx):
    opt = SimCArmSource.Options(pace="fast", fps=30.0, max_frames=400, image_size=(64, 64), phantom="straight", drop_rate=0.2, seed=4)
    src = SimCArmSource(opt, make_ctx())
    frames = await collect(src)
    await src.close()
    assert src.frames_fired == 400
    assert 50 <= src.frames_dropped <= 110                   # 80 expected
    assert len(frames) == 400 - src.frames_dropped
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert seqs[-1] - seqs[0] + 1 - len(seqs) <= src.frames_dropped   # gaps are the losses
    assert src.dose_mgy == pytest.approx(400 * dose_per_frame_ugy(30.0) / 1000)
    # the same seed drops the same frames
    again = SimCArmSource(opt, make_ctx())
    assert [f.seq for f in await collect(again)] == seqs
    await again.close()


async def test_frames_deterministic_by_seed(make_ctx):
    opt = SimCArmSource.Options(pace="fast", max_frames=3, image_size=SMALL, phantom="helix", seed=9, distractor=True, fiducials=True)
    a = await collect(SimCArmSource(opt, make_ctx()))
    b = await collect(SimCArmSource(opt, make_ctx()))
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a, b))
    assert not np.array_equal(a[0].image, a[1].image)


async def test_trajectory_end_stops_the_source(make_ctx):
    src = SimCArmSource(SimCArmSource.Options(pace="fast", fps=10.0, image_size=(32, 32), phantom="s_bend", speed_mm_s=40.0), make_ctx())
    frames = await collect(src)
    await src.close()
    s = [f.truth["s_mm"] for f in frames]
    L = get_phantom("s_bend").length_mm
    assert max(s) > 0.8 * L and s[-1] < 0.2 * L             # went forward and came back
    assert frames[-1].t_acquired - frames[0].t_acquired <= 2 * L / 40.0 + 3.0


class FakeWorld:
    def __init__(self) -> None:
        self.phantom = get_phantom("straight")
        self.calls: list[float] = []
        self.done = False

    def advance_to(self, t: float) -> float:
        self.calls.append(t)
        if len(self.calls) >= 5:
            self.done = True
        return 20.0 + 6.0 * (t - self.calls[0])


async def test_bench_mode_takes_s_from_the_world(make_ctx):
    world = FakeWorld()
    ctx = make_ctx(ManualClock(3.0), shared={"sim.world": world})
    src = SimCArmSource(SimCArmSource.Options(trajectory="bench", pace="fast", fps=10.0, image_size=SMALL, phantom="helix"), ctx)
    frames = await collect(src)
    await src.close()
    assert len(frames) == 5                                  # ends when the world is done
    assert world.calls == [f.t_acquired for f in frames]
    assert [f.truth["s_mm"] for f in frames] == pytest.approx([20.0, 20.6, 21.2, 21.8, 22.4])
    P = default_carm_for(world.phantom, SMALL)               # the world's phantom, not the option's
    assert np.allclose(frames[2].truth["pixel"], P.project(world.phantom.point_at(21.2)), atol=1e-3)


def test_image_size_must_match_the_registration(make_ctx):
    P = default_carm_for(get_phantom("helix"))
    with pytest.raises(InputError, match="image_size"):
        SimCArmSource(SimCArmSource.Options(image_size=(512, 512)), make_ctx(projection=P))
    with pytest.raises(InputError, match="image_size"):
        SimCArmSource(SimCArmSource.Options(image_size=(512,)), make_ctx())


async def test_unknown_phantom_is_an_input_error(make_ctx):
    src = SimCArmSource(SimCArmSource.Options(phantom="nope", image_size=SMALL), make_ctx())
    with pytest.raises(InputError, match="unknown phantom 'nope'"):
        await collect(src)
    await src.close()


async def test_close_ends_the_stream_and_the_executor(make_ctx):
    src = SimCArmSource(SimCArmSource.Options(pace="fast", image_size=SMALL, phantom="straight"), make_ctx())
    gen = src.frames()
    first = await gen.__anext__()
    await src.close()
    with pytest.raises(StopAsyncIteration):
        await gen.__anext__()
    assert first.seq == 0
    assert src._executor._shutdown
