"""The cia402 rotor against a simulated CiA 402 drive on python-can's virtual bus (real SDO, PDO,
NMT and heartbeat frames). Real time, kept short: the bus and the drive run on threads."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time

import pytest

from vistad import bus as topics
from vistad.bus import Bus
from vistad.clock import LoopClock
from vistad.errors import InputError
from vistad.plugins.rotors.cia402 import Cia402Rotor
from vistad.protocols import PluginContext
from vistad.types import FaultLevel, MagnetCommand, Sense
from tests.rotors.cia402_drive import SimDrive

pytestmark = pytest.mark.realtime
_channels = itertools.count()
GEAR, CPR = 4.0, 60.0          # 4:1 gearbox, rpm units: 1 magnet Hz = 240 rpm


def _cmd(seq: int, hz: float, sense: int = 1, rotating: bool = True) -> MagnetCommand:
    return MagnetCommand(seq=seq, t_issued=0.0, frame_seq=seq, milestone=0, position_mm=(0.0, 0.0, 90.0),
                         spin_axis=(0.0, 0.0, 1.0), field_axis=(1.0, 0.0, 0.0), sense=Sense(sense), frequency_hz=hz,
                         rotating=rotating, motor_sign=1, margin_mm=0.0, arm_move=False, reason="test")


@pytest.fixture
def channel():
    return f"vistad-test-{next(_channels)}-{time.monotonic_ns()}"


def _rotor(channel: str, faults: list, **kw) -> Cia402Rotor:
    o = Cia402Rotor.Options(**{"interface": "virtual", "channel": channel, "node_id": 5, "gear_ratio": GEAR, "counts_per_rev": CPR,
                               "acceleration_hz_s": 50.0, "quick_stop_hz_s": 200.0, "heartbeat_ms": 20, "heartbeat_timeout_s": 0.15,
                               "telemetry_ms": 10, "sdo_timeout_s": 0.2, **kw})
    return Cia402Rotor(o, PluginContext(clock=LoopClock(), bus=Bus(), report_fault=faults.append))


@contextlib.asynccontextmanager
async def _rig(channel: str, **kw):
    """A simulated drive and a cia402 rotor on one virtual bus (the rotor is not started);
    both are closed however the test ends."""
    drive = SimDrive(channel, node_id=5)
    faults: list = []
    rotor = _rotor(channel, faults, **kw)
    try:
        yield drive, rotor, faults
    finally:
        await rotor.close()
        drive.close()


async def _until(pred, timeout=2.0):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


async def test_enable_run_change_frequency_hold_close(channel):
    drive = SimDrive(channel, node_id=5)
    faults: list = []
    rotor = _rotor(channel, faults, sign=-1)
    try:
        await rotor.start()
        assert drive.state == "operation_enabled" and rotor.ready()
        assert drive.node.sdo["Modes of operation"].raw == 3
        assert drive.node.sdo["Producer heartbeat time"].raw == 20
        assert drive.node.sdo["Profile acceleration"].raw == round(50.0 * GEAR * CPR)
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.received and drive.received[-1] == (0x0F, -1200))   # 5 Hz * 4 * 60, sign -1
        await _until(lambda: abs(rotor.telemetry().frequency_hz - 5.0) < 0.05)
        tel = rotor.telemetry()
        assert tel.on and tel.sign == 1          # the configured sign undoes the drive's sign
        assert rotor.ctx.bus.latest(topics.ROTOR) is not None
        rotor.submit(_cmd(2, 2.0, sense=-1))     # reverse at 2 Hz
        await _until(lambda: drive.target == 480)
        await _until(lambda: abs(rotor.telemetry().frequency_hz - 2.0) < 0.05 and rotor.telemetry().sign == -1)
        rotor.hold("test hold")
        await _until(lambda: drive.state == "quick_stop_active" and drive.velocity == 0)
        assert drive.received[-1] == (0x02, 0)
        await _until(lambda: rotor.telemetry().frequency_hz == 0.0)
        rotor.submit(_cmd(3, 3.0))               # a new command re-enables after the quick stop
        await _until(lambda: drive.state == "operation_enabled" and drive.target == -720)
        assert faults == []
    finally:
        await rotor.close()
        assert drive.state == "switch_on_disabled" and drive.received[-1] == (0x00, 0)   # power stage off on close
        drive.close()


async def test_a_hold_during_re_enable_keeps_the_motor_stopped(channel):
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200)
        rotor.hold("first")
        await _until(lambda: drive.state == "quick_stop_active")
        rotor.submit(_cmd(2, 5.0))       # starts the re-enable on the SDO thread...
        rotor.hold("second")             # ...and a HOLD arrives before it completes
        await asyncio.sleep(0.3)
        assert drive.target == 0 and drive.velocity == 0 and drive.state == "quick_stop_active"
        assert not rotor.telemetry().on
        rotor.submit(_cmd(3, 2.0))       # only a new command after the HOLD runs again
        await _until(lambda: drive.state == "operation_enabled" and drive.target == 480)


async def test_fault_holds_with_error_code_and_resets_only_on_acknowledge(channel):
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200)
        drive.inject_fault(0x7500)               # e.g. EPOS4 "communication error"
        await _until(lambda: faults)
        f = faults[0]
        assert f.level is FaultLevel.HOLD and f.source == "rotor.cia402"
        assert "0x7500" in f.reason and f.detail["error_code"] == 0x7500 and f.detail["auto_clear"] is False
        assert not rotor.ready()
        await asyncio.sleep(0.1)
        assert drive.state == "fault"            # never reset on its own
        rotor.submit(_cmd(2, 5.0))               # a command while faulted sends nothing
        assert not any(cw & 0x80 for cw, _ in drive.received)
        await rotor.acknowledge()
        assert drive.state == "operation_enabled" and drive.target == 0 and rotor.ready()
        rotor.submit(_cmd(3, 1.0))
        await _until(lambda: drive.target == 240)


async def test_heartbeat_loss_holds(channel):
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        await _until(lambda: rotor.counts["heartbeats"] >= 3)
        assert rotor.ready() and faults == []
        drive.go_silent()
        await _until(lambda: faults, timeout=1.0)
        assert faults[0].level is FaultLevel.HOLD and "heartbeat lost" in faults[0].reason
        assert not rotor.ready()
        n = len(drive.received)
        rotor.submit(_cmd(1, 5.0))
        assert len(drive.received) == n          # nothing sent to a silent drive


async def test_drive_absent_at_start_up_is_one_clear_error(channel):
    rotor = _rotor(channel, [])
    with pytest.raises(InputError) as e:
        await rotor.start()
    msg = str(e.value)
    assert "node 5 on virtual:" in msg and "no CiA 402 drive answers" in msg and "node id and the bit rate" in msg
    assert "\n" not in msg
    await rotor.close()


async def test_drive_in_fault_at_start_up_is_reported_not_reset(channel):
    drive = SimDrive(channel, node_id=5)
    drive.inject_fault(0x2310)                   # over-current
    faults: list = []
    rotor = _rotor(channel, faults)
    try:
        await rotor.start()
        await _until(lambda: faults)
        assert "0x2310" in faults[0].reason and not rotor.ready() and drive.state == "fault"
    finally:
        await rotor.close()
        drive.close()


def test_listed_by_vistad_plugins(capsys):
    from vistad.cli import main

    assert main(["plugins"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.split()[:2] == ["rotor", "cia402"])
    assert "CiA 402" in line


async def test_a_bad_eds_file_is_one_clear_error(channel, tmp_path):
    rotor = _rotor(channel, [], eds=str(tmp_path / "missing.eds"))
    with pytest.raises(InputError, match=r"eds = .*cannot read the drive's EDS file"):
        await rotor.start()
    await rotor.close()


async def test_heartbeat_loss_quick_stops_a_drive_that_still_listens(channel):
    """A drive whose heartbeat stops may still hear the bus (its transmitter, the cable's TX pair,
    a bus-off on its side): the HOLD must still brake it, not leave it spinning at the last target."""
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200 and drive.velocity > 0)
        drive.go_silent()                        # no heartbeat, no TPDO; still receives
        await _until(lambda: faults, timeout=1.0)
        assert "heartbeat lost" in faults[0].reason
        await _until(lambda: drive.state == "quick_stop_active", timeout=0.5)   # the rotor braked by itself
        rotor.hold(f"HOLD: {faults[0].source}: {faults[0].reason}")            # and the daemon's HOLD brakes too
        assert drive.received[-1] == (0x02, 0)
        await _until(lambda: drive.velocity == 0, timeout=1.0)


async def test_hold_never_raises_on_a_dead_bus(channel):
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))

        def broken(*a, **k):
            raise OSError("Transmit buffer full")

        rotor._network.send_message = broken     # e.g. socketcan in bus-off
        rotor.hold("HOLD: test")                 # must not raise into the daemon's hold path
        assert rotor.counts["holds"] == 1


@pytest.mark.parametrize("nmt", ["PRE-OPERATIONAL", "INITIALISING"])
async def test_drive_leaving_nmt_operational_holds_and_brakes_by_sdo(channel, nmt):
    """A drive that drops out of NMT OPERATIONAL (its own comm-error reaction 0x1029, another
    master's NMT command, a reboot) still sends heartbeats but ignores every PDO: the rotor must
    see it in the heartbeat's state, HOLD, and brake it with the controlword by SDO."""
    async with _rig(channel) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200 and drive.velocity > 100)
        drive.node.nmt.state = nmt                 # heartbeats go on, carrying the new NMT state
        if nmt == "INITIALISING":                  # a reboot: boot-up, then PRE-OPERATIONAL
            drive.node.nmt.state = "PRE-OPERATIONAL"
        await _until(lambda: faults, timeout=1.0)
        assert faults[0].level is FaultLevel.HOLD and "NMT" in faults[0].reason
        assert faults[0].detail["auto_clear"] is False
        assert not rotor.ready()
        await _until(lambda: 0x02 in drive.sdo_controlwords, timeout=1.0)   # the PDO would be ignored
        await _until(lambda: drive.velocity == 0, timeout=1.0)
        rotor.hold("HOLD: test")
        await asyncio.sleep(0.1)
        n = len(drive.received)
        rotor.submit(_cmd(2, 5.0))                 # not ready: nothing is sent, nothing re-enables
        await asyncio.sleep(0.2)
        assert len(drive.received) == n and not rotor.ready()


async def test_fault_reset_waits_for_a_drive_that_clears_its_fault_a_few_cycles_later(channel):
    drive = SimDrive(channel, node_id=5)
    drive.reset_delay_s = 0.03                   # the statusword still reads FAULT right after the edge
    faults: list = []
    rotor = _rotor(channel, faults)
    try:
        await rotor.start()
        drive.inject_fault(0x3210)               # over-voltage
        await _until(lambda: faults)
        await rotor.acknowledge()
        assert rotor.ready() and drive.state == "operation_enabled" and drive.target == 0
        assert rotor.stats()["error_code"] is None
    finally:
        await rotor.close()
        drive.close()


async def test_a_fault_that_persists_stays_faulted_after_acknowledge(channel):
    drive = SimDrive(channel, node_id=5)
    drive.reset_delay_s = 10.0                   # the cause is still there: the drive stays in FAULT
    faults: list = []
    rotor = _rotor(channel, faults, enable_timeout_s=0.2)
    try:
        await rotor.start()
        drive.inject_fault(0x3210)
        await _until(lambda: faults)
        await rotor.acknowledge()
        assert not rotor.ready() and drive.state == "fault"
        assert rotor.stats()["error_code"] == 0x3210
    finally:
        await rotor.close()
        drive.close()


@pytest.mark.parametrize("braking", [True, False])
async def test_re_enable_after_quick_stop_on_a_drive_that_ends_it_in_switch_on_disabled(channel, braking):
    """Quick stop option code 2 (EPOS4's default): no transition 16; after braking the drive goes
    to SWITCH ON DISABLED. A command during or after the braking must still run, at once."""
    drive = SimDrive(channel, node_id=5)
    drive.quick_stop_option = 2
    rotor = _rotor(channel, [], enable_timeout_s=1.0)
    try:
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200 and drive.velocity == 1200)
        rotor.hold("test hold")
        if not braking:
            await _until(lambda: drive.state == "switch_on_disabled")
        rotor.submit(_cmd(2, 2.0))               # one command only: it must not be lost
        await _until(lambda: drive.state == "operation_enabled" and drive.target == 480, timeout=0.6)
        assert rotor.ready() and not rotor._held
    finally:
        await rotor.close()
        drive.close()


@pytest.mark.parametrize("kw,key", [({"gear_ratio": 10000.0, "counts_per_rev": 4096.0 * 4}, "max_frequency_hz"),
                                    ({"counts_per_rev": 1e7, "max_frequency_hz": 1.0, "acceleration_hz_s": 1.0, "quick_stop_hz_s": 1000.0}, "quick_stop_hz_s")])
def test_options_whose_drive_values_do_not_fit_are_one_clear_error(channel, kw, key):
    """0x60FF is INTEGER32 and 0x6083..0x6085 UNSIGNED32: a gear ratio x counts that overflows them
    was a ValueError deep in canopen's encoder (a traceback at start, or at the first fast command)."""
    o = Cia402Rotor.Options(interface="virtual", channel=channel, **kw)
    with pytest.raises(InputError, match=rf"\[rotor.cia402\] {key} = "):
        Cia402Rotor(o, PluginContext(clock=LoopClock(), bus=Bus(), report_fault=lambda f: None))


@pytest.mark.parametrize("state", ["switch_on_disabled", "quick_stop_active", "ready_to_switch_on"])
async def test_drive_leaving_operation_enabled_by_itself_is_a_hold_not_a_silent_re_enable(channel, state):
    """An emergency stop on the drive's STO input (or a limit, the vendor tool) takes it out of
    OPERATION ENABLED without a fault. The rotor must report a sticky HOLD (the operator resumes
    explicitly), not re-enable and spin the magnet up again at the next command."""
    drive = SimDrive(channel, node_id=5)
    faults: list = []
    rotor = _rotor(channel, faults)
    rotor.ctx.report_fault = lambda f: (faults.append(f), rotor.hold(f"HOLD: {f.source}: {f.reason}"))   # as the daemon
    try:
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.target == 1200 and drive.velocity > 0)
        drive.drop_to(state)
        await _until(lambda: faults, timeout=1.0)
        f = faults[0]
        assert f.level is FaultLevel.HOLD and f.detail["auto_clear"] is False and "left OPERATION ENABLED" in f.reason
        assert rotor.telemetry().on is False
    finally:
        await rotor.close()
        drive.close()


async def test_own_hold_and_re_enable_are_not_reported_as_the_drive_leaving_by_itself(channel):
    drive = SimDrive(channel, node_id=5)
    drive.quick_stop_option = 2
    faults: list = []
    rotor = _rotor(channel, faults)
    try:
        await rotor.start()
        for k in range(3):
            rotor.submit(_cmd(2 * k + 1, 5.0))
            await _until(lambda: drive.state == "operation_enabled" and drive.velocity == 1200)
            rotor.hold("test")
            await _until(lambda: drive.state == "switch_on_disabled")
        await asyncio.sleep(0.05)
        assert faults == []
    finally:
        await rotor.close()
        drive.close()


async def test_the_drive_faults_by_itself_when_vistad_goes_silent(channel):
    """vistad killed or its loop hung: nothing sends the quick stop. The drive watches vistad's
    heartbeat (0x1016, sent from the loop) and faults by itself (0x6007 = 1); a clean close turns
    the watchdog off first so that the drive does not fault."""
    async with _rig(channel, master_heartbeat_ms=20, drive_watchdog_ms=100) as (drive, rotor, faults):
        await rotor.start()
        assert drive.node.sdo[0x1016][1].raw == (127 << 16) | 100 and drive.node.sdo[0x6007].raw == 1
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.velocity == 1200)
        await asyncio.sleep(0.3)
        assert drive.state == "operation_enabled"      # the heartbeat keeps it running
        rotor._task.cancel()                           # the control loop stops (killed, hung)
        await _until(lambda: drive.state == "fault" and drive.velocity == 0, timeout=1.0)
        assert drive.error_code == 0x8130


async def test_without_the_watchdog_a_silent_vistad_leaves_the_drive_spinning(channel):
    """The hazard the watchdog closes, shown on the same drive: drive_watchdog_ms = 0."""
    async with _rig(channel, drive_watchdog_ms=0) as (drive, rotor, faults):
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.velocity == 1200)
        rotor._task.cancel()
        await asyncio.sleep(0.4)
        assert drive.state == "operation_enabled" and drive.velocity == 1200


async def test_a_clean_close_turns_the_drive_watchdog_off(channel):
    drive = SimDrive(channel, node_id=5)
    rotor = _rotor(channel, [], master_heartbeat_ms=20, drive_watchdog_ms=100)
    try:
        await rotor.start()
        await asyncio.sleep(0.1)
        await rotor.close()
        assert drive.node.sdo[0x1016][1].raw == 0
        await asyncio.sleep(0.3)
        assert drive.state == "switch_on_disabled"     # power stage off, not faulted
    finally:
        drive.close()


@pytest.mark.parametrize("kw,key", [({"master_heartbeat_ms": 0}, "drive_watchdog_ms"),
                                    ({"master_heartbeat_ms": 200, "drive_watchdog_ms": 250}, "drive_watchdog_ms"),
                                    ({"master_node_id": 5}, "master_node_id")])
def test_bad_watchdog_options_are_one_clear_error(channel, kw, key):
    with pytest.raises(InputError, match=rf"\[rotor.cia402\] {key} = "):
        _rotor(channel, [], **kw)


@pytest.mark.parametrize("hold_first", [False, True])
async def test_close_brakes_to_standstill_then_powers_off(channel, hold_first):
    """Shutdown on a turning motor lets the magnet coast for as long as it likes; and after a HOLD
    a drive with quick stop option 5..8 stays energised in QUICK STOP ACTIVE, where Shutdown is no
    transition at all. Close brakes (quick stop), waits for standstill, then disables the voltage."""
    drive = SimDrive(channel, node_id=5)
    rotor = _rotor(channel, [], quick_stop_hz_s=20.0)   # 5 Hz -> 0 in 0.25 s
    try:
        await rotor.start()
        rotor.submit(_cmd(1, 5.0))
        await _until(lambda: drive.velocity == 1200)
        if hold_first:
            rotor.hold("HOLD: shutdown")
    finally:
        await rotor.close()
        drive.close()
    k = max(i for i, (cw, _) in enumerate(drive.received) if cw == 0x02)
    off = next(i for i, (cw, _) in enumerate(drive.received) if i > k and cw == 0x00)
    # standstill = below 0.02 magnet Hz (4.8 rpm here; the drive reports whole rpm), not mid-brake
    assert abs(drive.velocity_at[off]) <= 0.02 * GEAR * CPR and drive.state == "switch_on_disabled"
