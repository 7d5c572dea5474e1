"""free_twist with a magnet mounted off the flange's axis (the flow/sinusoid cells' mount: 80 mm
out, spin axis across the flange): the magnet lands on its target, in joint and Cartesian mode.
Before the fix the IK tracked the flange with the twist free and the magnet swung off by mm."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from .fri_helpers import wait_for
from .test_fri_output import cmd, make_bench

pytestmark = pytest.mark.looptime

ACROSS = {"position_mm": [0.0, 0.0, 80.0], "quaternion_wxyz": [0.707107, 0.0, 0.707107, 0.0]}


@pytest.mark.parametrize("mode", ["joint", "cartesian"])
async def test_off_axis_magnet_reaches_its_target_with_free_twist(mode):
    b = await make_bench(period_ms=10, free_twist=True, flange_to_magnet=ACROSS, command_mode=mode)
    try:
        target = (25.0, -15.0, 10.0)
        axis = Rotation.from_euler("x", 60.0, degrees=True).apply([0.0, 0.0, 1.0])   # twin frame = magnet0
        b.out.submit(cmd(target, axis))
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 10.0)
        await b.clock.sleep(0.2)
        tel = b.tel
        assert tel.magnet_position_mm == pytest.approx(target, abs=0.05)
        assert abs(float(np.dot(np.array(tel.magnet_spin_axis), axis))) == pytest.approx(1.0, abs=1e-4)
        assert not b.faults and b.emu.stats.safety_stops == 0
    finally:
        await b.close()
