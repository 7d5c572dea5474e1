"""POST /api/resume after the C-arm was off: the daemon images first and resumes on the first
fresh state; the API waits for that and answers with how it ended (the new state, or 409 with
why not), so `vistad ctl resume` does not report PAUSED for a resume that is under way."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import pytest

from vistad.clock import LoopClock
from vistad.errors import TransitionError
from vistad.io.api import await_resume
from vistad.loop.supervisor import State


def _daemon() -> SimpleNamespace:
    return SimpleNamespace(config=SimpleNamespace(navigation=SimpleNamespace(max_stale_s=1.0)), clock=LoopClock(),
                           resume_pending_since=0.0, supervisor=SimpleNamespace(state=State.PAUSED))


@pytest.mark.looptime
async def test_the_reply_waits_for_the_first_fresh_image():
    d = _daemon()

    def fresh_image():
        d.resume_pending_since = None
        d.supervisor.state = State.NAVIGATING

    asyncio.get_running_loop().call_later(0.15, fresh_image)
    t0 = d.clock.now()
    assert await await_resume(d) == "NAVIGATING"
    assert 0.15 <= d.clock.now() - t0 < 0.25


@pytest.mark.looptime
async def test_no_fresh_image_is_a_refusal_naming_why():
    d = _daemon()

    def given_up():  # the daemon's watchdog gives the wait up after max_stale_s
        d.resume_pending_since = None

    asyncio.get_running_loop().call_later(1.0, given_up)
    with pytest.raises(TransitionError, match=r"no fresh navigation state within navigation.max_stale_s = 1.0 s"):
        await await_resume(d)
