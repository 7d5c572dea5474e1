"""The ``cia402`` rotor: the magnet's motor on a CiA 402 servo drive over CANopen (Maxon EPOS4,
Faulhaber MC, most servo drives), with the ``canopen`` package on ``python-can``.

Bring-up (``start``, on the rotor's own SDO thread, never on the loop): open the CAN interface,
read the statusword by SDO (no answer = one clear error: the drive is absent), NMT
pre-operational, producer heartbeat (0x1017), profile velocity mode (0x6060 = 3), profile
acceleration/deceleration (0x6083/0x6084) and quick-stop deceleration (0x6085), the PDO maps
(RPDO1 = controlword 0x6040 + target velocity 0x60FF; TPDO1 = statusword 0x6041 + velocity
actual 0x606C, on change and every ``telemetry_ms``), NMT start, then the CiA 402 state machine
shutdown -> switch on -> enable operation with target velocity 0. A drive found in FAULT is not
reset (only an acknowledge does that): the fault is reported and the rotor stays not ready.

Per command (on the loop, one PDO, no SDO): ``0x60FF = sign * s * f * gear_ratio *
counts_per_rev`` in the drive's velocity unit (counts per second of the MOTOR shaft with
``counts_per_rev`` counts per motor turn; ``counts_per_rev = 60`` makes it rpm, EPOS4's default
unit), with ``s`` the physical spin sign (``sense * motor_sign``, flipped when the arm holds the
magnet's axis along -spin_axis, as :mod:`vistad.plugins.outputs.null_rotor` documents) and
``sign`` (+1/-1) the config's mounting sign. Telemetry (:class:`~vistad.types.RotorTelemetry` on
``bus.ROTOR``) is the drive's velocity actual (0x606C) converted back to magnet Hz.

Safety: ``hold`` = quick stop (controlword 0x0002, the drive brakes at 0x6085); the next
rotating command re-enables. ``close`` = quick stop and wait for standstill, then disable voltage
(0x0000: power stage off, from QUICK STOP ACTIVE too), NMT pre-operational. A statusword FAULT is a HOLD fault whose reason carries the drive's error code
(0x603F, read by SDO off the loop); :meth:`Cia402Rotor.acknowledge` (called on an operator
acknowledge) is the only fault reset (controlword bit 7). No heartbeat from the drive for
``heartbeat_timeout_s`` is a HOLD fault (and a quick stop is sent at once, in case the drive
still listens) and ``ready()`` is False until heartbeats return. A heartbeat whose NMT state is not
OPERATIONAL after start-up (the drive ignores PDOs then) is a latched HOLD fault, braked by SDO.

The drive watches vistad too: vistad's heartbeat (``master_node_id``, every
``master_heartbeat_ms``, sent from the control loop so that a hung loop stops it) is the drive's
consumer heartbeat (0x1016, ``drive_watchdog_ms``) with 0x6007 = 1 (abort connection: fault), so a
killed or hung vistad does not leave the magnet spinning at the last target.

Threads: python-can's notifier thread delivers PDOs and heartbeats; they are handed to the loop
with ``call_soon_threadsafe`` and handled there. Every SDO runs on the rotor's single SDO thread.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import structlog

from vistad import bus as topics
from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.rotors.null import spin_command_ok
from vistad.protocols import PluginContext
from vistad.types import Fault, FaultLevel, FrameRecord, MagnetCommand, RotorTelemetry

log = structlog.get_logger(__name__)

# CiA 402 controlwords and statusword patterns (CiA 402-2, the device control state machine)
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080
MODE_PROFILE_VELOCITY = 3
NMT_OPERATIONAL = 0x05        # the heartbeat's state byte (CiA 301); 0x00 boot-up, 0x04 stopped, 0x7F pre-operational
NMT_STATE_NAMES = {0x00: "boot-up", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


def drive_state(sw: int) -> str:
    """The CiA 402 state named by a statusword."""
    if sw & 0x4F == 0x00:
        return "not_ready_to_switch_on"
    if sw & 0x4F == 0x40:
        return "switch_on_disabled"
    if sw & 0x6F == 0x21:
        return "ready_to_switch_on"
    if sw & 0x6F == 0x23:
        return "switched_on"
    if sw & 0x6F == 0x27:
        return "operation_enabled"
    if sw & 0x6F == 0x07:
        return "quick_stop_active"
    if sw & 0x4F == 0x0F:
        return "fault_reaction_active"
    if sw & 0x4F == 0x08:
        return "fault"
    return "unknown"


def build_object_dictionary() -> Any:
    """The CiA 301/402 objects this rotor uses, for a drive without an EDS file at hand."""
    from canopen import objectdictionary as odm
    from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable

    def var(name: str, idx: int, sub: int, dt: int, access: str = "rw", default: int = 0) -> ODVariable:
        v = ODVariable(name, idx, sub)
        v.data_type, v.access_type, v.default = dt, access, default
        return v

    od = ObjectDictionary()
    od.add_object(var("Producer heartbeat time", 0x1017, 0, odm.UNSIGNED16))
    chb = ODRecord("Consumer heartbeat time", 0x1016)
    chb.add_member(var("Highest sub-index supported", 0x1016, 0, odm.UNSIGNED8, "ro", 1))
    chb.add_member(var("Consumer heartbeat time 1", 0x1016, 1, odm.UNSIGNED32))
    od.add_object(chb)
    od.add_object(var("Abort connection option code", 0x6007, 0, odm.INTEGER16, default=1))
    for kind, com, mp, cob in (("RPDO", 0x1400, 0x1600, 0x200), ("TPDO", 0x1800, 0x1A00, 0x180)):
        for k in range(4):
            rec = ODRecord(f"{kind}{k + 1} communication parameter", com + k)
            rec.add_member(var("Highest sub-index supported", com + k, 0, odm.UNSIGNED8, "ro", 5))
            rec.add_member(var("COB-ID", com + k, 1, odm.UNSIGNED32, default=cob + 0x100 * k))
            rec.add_member(var("Transmission type", com + k, 2, odm.UNSIGNED8, default=255))
            rec.add_member(var("Inhibit time", com + k, 3, odm.UNSIGNED16))
            rec.add_member(var("Event timer", com + k, 5, odm.UNSIGNED16))
            od.add_object(rec)
            m = ODRecord(f"{kind}{k + 1} mapping parameter", mp + k)
            m.add_member(var("Number of mapped objects", mp + k, 0, odm.UNSIGNED8))
            for j in range(1, 9):
                m.add_member(var(f"Mapped object {j}", mp + k, j, odm.UNSIGNED32))
            od.add_object(m)
    for name, idx, dt in (("Error code", 0x603F, odm.UNSIGNED16), ("Controlword", 0x6040, odm.UNSIGNED16),
                          ("Statusword", 0x6041, odm.UNSIGNED16), ("Modes of operation", 0x6060, odm.INTEGER8),
                          ("Velocity actual value", 0x606C, odm.INTEGER32), ("Profile acceleration", 0x6083, odm.UNSIGNED32),
                          ("Profile deceleration", 0x6084, odm.UNSIGNED32), ("Quick stop deceleration", 0x6085, odm.UNSIGNED32),
                          ("Target velocity", 0x60FF, odm.INTEGER32)):
        od.add_object(var(name, idx, 0, dt))
    return od


class Cia402Rotor:
    """Magnet motor on a CiA 402 drive over CANopen (kind "rotor", name "cia402")."""

    name: ClassVar[str] = "cia402"
    acknowledges_faults: ClassVar[bool] = True  # a drive fault is reset only by the operator's acknowledge
    kind: ClassVar[str] = "rotor"

    @dataclass(frozen=True)
    class Options:
        interface: str = field(default="socketcan", metadata={"help": "python-can interface (socketcan, pcan, kvaser, ixxat, virtual, ...)"})
        channel: str = field(default="can0", metadata={"help": "python-can channel (e.g. can0, PCAN_USBBUS1)"})
        bitrate: int = field(default=1_000_000, metadata={"choices": (125_000, 250_000, 500_000, 800_000, 1_000_000), "help": "CAN bit rate (bit/s), as the drive is set"})
        node_id: int = field(default=1, metadata={"min": 1, "max": 127, "help": "the drive's CANopen node id"})
        gear_ratio: float = field(default=1.0, metadata={"min": 1e-6, "help": "motor turns per magnet turn"})
        counts_per_rev: float = field(default=60.0, metadata={"min": 1e-6, "help": "drive velocity units per (motor rev/s): 60 = rpm, encoder counts for counts/s"})
        acceleration_hz_s: float = field(default=25.0, metadata={"min": 0.1, "help": "profile acceleration/deceleration, magnet Hz per second"})
        quick_stop_hz_s: float = field(default=100.0, metadata={"min": 0.1, "help": "quick-stop (HOLD) deceleration, magnet Hz per second"})
        sign: int = field(default=1, metadata={"choices": (1, -1), "help": "-1 when a positive drive velocity turns the magnet negatively about its axis"})
        max_frequency_hz: float = field(default=20.0, metadata={"min": 0.0, "help": "commands above this are clamped to it"})
        heartbeat_ms: int = field(default=100, metadata={"min": 10, "max": 10000, "help": "the drive's producer heartbeat period (written to 0x1017)"})
        heartbeat_timeout_s: float = field(default=0.35, metadata={"min": 0.02, "help": "no heartbeat this long = HOLD"})
        telemetry_ms: int = field(default=20, metadata={"min": 1, "max": 1000, "help": "TPDO1 event timer (statusword + velocity actual)"})
        publish_hz: float = field(default=50.0, metadata={"min": 1.0, "max": 1000.0, "help": "telemetry publication and heartbeat check rate"})
        master_node_id: int = field(default=127, metadata={"min": 1, "max": 127, "help": "the node id vistad's own heartbeat goes out as (COB-ID 0x700 + id): a free id on the bus"})
        master_heartbeat_ms: int = field(default=50, metadata={"min": 0, "max": 10000, "help": "vistad's heartbeat period, sent from the control loop; 0 = none (and no drive watchdog)"})
        drive_watchdog_ms: int = field(default=250, metadata={"min": 0, "max": 65535, "help": "the drive's consumer heartbeat time (0x1016) on vistad's heartbeat: silent this long (vistad killed, hung, the cable out) and the drive faults by itself (0x6007 = 1); 0 = off"})
        sdo_timeout_s: float = field(default=0.5, metadata={"min": 0.01, "help": "SDO response timeout"})
        enable_timeout_s: float = field(default=1.0, metadata={"min": 0.01, "help": "each state-machine step must complete within this"})
        eds: str | None = field(default=None, metadata={"help": "the drive's EDS file (default: the built-in CiA 402 dictionary)"})

    def __init__(self, options: "Cia402Rotor.Options", ctx: PluginContext) -> None:
        self.options = options
        self.ctx = ctx
        self._units = options.gear_ratio * options.counts_per_rev   # drive velocity units per magnet Hz
        # the drive's objects are 32-bit: a value that does not fit is a config mistake, said here
        # (not a struct.error from the PDO encoder at the first fast command)
        for key, hz, limit, obj in (("max_frequency_hz", options.max_frequency_hz, 2**31 - 1, "target velocity 0x60FF (INTEGER32)"),
                                    ("acceleration_hz_s", options.acceleration_hz_s, 2**32 - 1, "profile acceleration 0x6083 (UNSIGNED32)"),
                                    ("quick_stop_hz_s", options.quick_stop_hz_s, 2**32 - 1, "quick stop deceleration 0x6085 (UNSIGNED32)")):
            if abs(hz) * self._units > limit:
                raise InputError(f"[rotor.cia402] {key} = {hz:g} x gear_ratio {options.gear_ratio:g} x counts_per_rev "
                                 f"{options.counts_per_rev:g} = {abs(hz) * self._units:.6g} does not fit the drive's {obj}")
        if options.drive_watchdog_ms:
            if not options.master_heartbeat_ms:
                raise InputError(f"[rotor.cia402] drive_watchdog_ms = {options.drive_watchdog_ms}: needs master_heartbeat_ms > 0 "
                                 "(the drive watches vistad's heartbeat); set drive_watchdog_ms = 0 to run without the watchdog")
            if options.drive_watchdog_ms < 2 * options.master_heartbeat_ms or options.drive_watchdog_ms * 1e-3 < 2.0 / options.publish_hz:
                raise InputError(f"[rotor.cia402] drive_watchdog_ms = {options.drive_watchdog_ms}: expected at least twice "
                                 f"master_heartbeat_ms ({options.master_heartbeat_ms}) and two publish_hz periods "
                                 f"({2000.0 / options.publish_hz:g} ms): a late heartbeat must not fault the drive")
            if options.master_node_id == options.node_id:
                raise InputError(f"[rotor.cia402] master_node_id = {options.master_node_id}: the drive's own node id; expected a free id")
        self._sdo = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="cia402-sdo")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._network: Any = None
        self._node: Any = None
        self._task: asyncio.Task[None] | None = None
        self._send_lock = threading.Lock()
        self._busy: asyncio.Future | None = None     # an SDO-thread job under way (re-enable, reset)
        self._statusword = 0
        self._velocity = 0                       # drive units, from TPDO1
        self._t_heartbeat: float | None = None
        self._heartbeat_lost = False
        self._nmt_lost: str | None = None      # the NMT state the drive left OPERATIONAL for (latched)
        self._faulted = False
        self._error_code: int | None = None
        self._held = False
        self._target = 0                         # drive units last sent
        self._cmd_hz = 0.0
        self._cmd_sign = 1
        self._cmd_axis: tuple[float, float, float] | None = None
        self._flip = 1
        self._last_sign = 1
        self._unsubscribe: Any = None
        self._t_master_hb: float | None = None
        self._watchdog_on = False
        self.counts = {"commands": 0, "rejected": 0, "clamped": 0, "holds": 0, "pdos_sent": 0, "tpdos": 0,
                       "heartbeats": 0, "faults": 0, "fault_resets": 0, "published": 0}

    # -- bring-up (SDO thread) -----------------------------------------------------------------
    def _open(self) -> None:
        import can
        import canopen

        o = self.options
        where = f"[rotor.cia402] node {o.node_id} on {o.interface}:{o.channel} at {o.bitrate} bit/s"
        if o.eds:
            path = self.ctx.resolve_path(o.eds)
            try:
                od = canopen.import_od(str(path), o.node_id)
            except Exception as e:   # a missing or malformed EDS: one clear line, not a traceback
                raise InputError(f"[rotor.cia402] eds = {o.eds!r}: cannot read the drive's EDS file {path} ({e})") from None
        else:
            od = build_object_dictionary()
        net = canopen.Network()
        try:
            net.connect(interface=o.interface, channel=o.channel, bitrate=o.bitrate)
        except (OSError, can.CanError, ValueError, ImportError) as e:
            raise InputError(f"{where}: cannot open the CAN interface ({e})") from None
        self._network = net
        node = canopen.RemoteNode(o.node_id, od)
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = o.sdo_timeout_s
        node.sdo.MAX_RETRIES = 1      # canopen counts tries: 1 = no retry (0 would retry forever)
        self._node = node
        try:
            sw = int(node.sdo["Statusword"].raw)
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as e:
            raise InputError(f"{where}: no CiA 402 drive answers ({e}); check its power, the wiring and "
                             "termination, the node id and the bit rate") from None
        loop = self._loop
        assert loop is not None
        node.nmt.add_heartbeat_callback(lambda state: loop.call_soon_threadsafe(self._on_heartbeat, state))
        node.nmt.send_command(0x80)                                   # pre-operational: configure
        node.sdo["Producer heartbeat time"].raw = o.heartbeat_ms
        if o.drive_watchdog_ms:
            # the drive watches vistad: monitoring starts at the first heartbeat, which the loop
            # sends once running; silence then faults the drive (0x6007 = 1: fault signal)
            try:
                node.sdo[0x1016][1].raw = (o.master_node_id << 16) | o.drive_watchdog_ms
                self._watchdog_on = True
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError, KeyError) as e:
                raise InputError(f"{where}: the drive takes no consumer heartbeat (0x1016: {e}), so it would spin on if vistad "
                                 "died; set drive_watchdog_ms = 0 to run without that watchdog") from None
            try:
                node.sdo[0x6007].raw = 1
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError, KeyError) as e:
                log.warning("rotor_abort_connection_option_unset", rotor=self.name, error=str(e),
                            hint="the drive's own reaction to a lost heartbeat applies (check it in the vendor tool)")
        node.sdo["Modes of operation"].raw = MODE_PROFILE_VELOCITY
        node.sdo["Profile acceleration"].raw = self._units_abs(o.acceleration_hz_s)
        node.sdo["Profile deceleration"].raw = self._units_abs(o.acceleration_hz_s)
        node.sdo["Quick stop deceleration"].raw = self._units_abs(o.quick_stop_hz_s)
        node.rpdo.read(from_od=True)
        node.tpdo.read(from_od=True)
        for k in (2, 3, 4):
            node.rpdo[k].enabled = False
            node.tpdo[k].enabled = False
        r, t = node.rpdo[1], node.tpdo[1]
        r.clear()
        r.add_variable("Controlword")
        r.add_variable("Target velocity")
        r.cob_id, r.trans_type, r.enabled = 0x200 + o.node_id, 255, True
        t.clear()
        t.add_variable("Statusword")
        t.add_variable("Velocity actual value")
        t.cob_id, t.trans_type, t.event_timer, t.enabled = 0x180 + o.node_id, 255, o.telemetry_ms, True
        node.rpdo.save()
        node.tpdo.save()
        t.add_callback(lambda m: loop.call_soon_threadsafe(self._on_tpdo, int(m["Statusword"].raw), int(m["Velocity actual value"].raw)))
        node.nmt.send_command(0x01)                                   # operational: PDOs run
        loop.call_soon_threadsafe(self._set_statusword, sw)
        if drive_state(sw) in ("fault", "fault_reaction_active"):
            return   # reported on the loop; only an acknowledge resets it
        loop.call_soon_threadsafe(self._set_statusword, self._enable(0))

    def _units_abs(self, hz: float) -> int:
        return int(round(abs(hz) * self._units))

    def _send(self, controlword: int, target: int) -> None:
        """RPDO1: controlword + target velocity (one CAN frame; safe from any thread)."""
        with self._send_lock:   # the loop and the SDO thread both send; one frame at a time
            r = self._node.rpdo[1]
            r["Controlword"].raw = controlword
            r["Target velocity"].raw = int(target)
            r.transmit()
            self.counts["pdos_sent"] += 1

    def _wait_state(self, want: tuple[str, ...], what: str, resend: tuple[int, int] | None = None,
                    fault_ends: bool = True) -> int:
        """Poll the statusword by SDO until the drive is in one of ``want`` (SDO thread),
        repeating the controlword ``resend`` every 20 ms (a PDO is not acknowledged: a drive
        that was still entering OPERATIONAL when it went out has not seen it). A FAULT ends the
        wait at once unless ``fault_ends`` is False (a fault reset: the drive clears its fault a
        cycle or more after the reset edge, so FAULT is what it reads at first)."""
        t_end = time.monotonic() + self.options.enable_timeout_s
        t_resend = time.monotonic() + 0.02
        while True:
            sw = int(self._node.sdo["Statusword"].raw)
            st = drive_state(sw)
            if st in want:
                return sw
            if (fault_ends and st in ("fault", "fault_reaction_active")) or time.monotonic() > t_end:
                raise _DriveError(f"{what}: drive in {st} (statusword 0x{sw:04X})", sw)
            time.sleep(0.002)
            if resend is not None and time.monotonic() >= t_resend:
                self._send(*resend)
                t_resend = time.monotonic() + 0.02

    def _enable(self, target: int) -> int:
        """shutdown -> switch on -> enable operation, then the target (SDO thread); returns the
        statusword that confirmed operation enabled."""
        sw = int(self._node.sdo["Statusword"].raw)
        st = drive_state(sw)
        if st == "quick_stop_active":
            # transition 16 exists only with quick stop option codes 5..8 (0x605A); with 1..4
            # (EPOS4's default 2) the drive brakes and then goes to SWITCH ON DISABLED, where the
            # full sequence below takes over
            self._send(CW_ENABLE_OPERATION, target)
            sw = self._wait_state(("operation_enabled", "switch_on_disabled"), "enable after quick stop",
                                  (CW_ENABLE_OPERATION, target))
            st = drive_state(sw)
            if st == "operation_enabled":
                return sw
        if st != "operation_enabled":
            for cw, want, what in ((CW_SHUTDOWN, "ready_to_switch_on", "shutdown"),
                                   (CW_SWITCH_ON, "switched_on", "switch on"),
                                   (CW_ENABLE_OPERATION, "operation_enabled", "enable operation")):
                self._send(cw, 0)
                sw = self._wait_state((want,), what, (cw, 0))
        self._send(CW_ENABLE_OPERATION, target)
        return sw

    # -- Output protocol -----------------------------------------------------------------------
    async def start(self) -> None:
        if self._task is not None:
            return
        self._loop = asyncio.get_running_loop()
        try:
            await self._loop.run_in_executor(self._sdo, self._open)
        except _DriveError as e:
            await self._loop.run_in_executor(self._sdo, self._shutdown_network)
            raise InputError(f"[rotor.cia402] node {self.options.node_id}: the drive would not enable ({e})") from None
        except BaseException:
            await self._loop.run_in_executor(self._sdo, self._shutdown_network)
            raise
        self._t_heartbeat = self.ctx.clock.now()   # the timeout runs from here
        self._unsubscribe = self.ctx.bus.subscribe(topics.ARM, self._on_arm)
        self._task = self._loop.create_task(self._run(), name="rotor-cia402")
        log.info("rotor_started", rotor=self.name, node_id=self.options.node_id, state=drive_state(self._statusword))
        self._publish()

    def submit(self, command: MagnetCommand) -> None:
        self.counts["commands"] += 1
        f = command.frequency_hz
        sense = int(command.sense)
        if not spin_command_ok(command):
            self.counts["rejected"] += 1
            log.warning("rotor_command_rejected", rotor=self.name, seq=command.seq, frequency_hz=f, sense=sense)
            self.ctx.report_fault(Fault(f"rotor.{self.name}", "bad_command", FaultLevel.WARN, self.ctx.clock.now(),
                                        {"seq": command.seq, "frequency_hz": f, "sense": sense, "motor_sign": command.motor_sign}))
            return
        if f > self.options.max_frequency_hz:
            self.counts["clamped"] += 1
            f = self.options.max_frequency_hz
        self._cmd_axis = tuple(float(x) for x in command.spin_axis)  # type: ignore[assignment]
        arm = self.ctx.bus.latest(topics.ARM)
        if arm is not None:
            self._follow_axis(arm, resend=False)
        self._cmd_sign = sense * command.motor_sign
        self._cmd_hz = float(f) if command.rotating else 0.0
        self._apply()

    def record(self, record: FrameRecord) -> None:
        """Nothing to record: the drive's state goes out as telemetry."""

    def hold(self, reason: str) -> None:
        self.counts["holds"] += 1
        self._cmd_hz = 0.0          # a hold forgets the spin: only a new command restarts it
        self._held = True
        self._target = 0
        self._quick_stop()
        log.info("rotor_hold", rotor=self.name, reason=reason)
        self._publish()

    def _quick_stop(self) -> None:
        """Send the quick stop, best effort. Sent even when the drive's heartbeat is lost: a
        drive that stopped talking may still be listening (its transmitter, a bus-off on its
        side) and would otherwise spin on at the last target. Never raises: a HOLD must reach
        every output even on a dead bus."""
        if self._node is None:
            return
        try:
            self._send(CW_QUICK_STOP, 0)
        except Exception as e:
            log.error("rotor_quick_stop_failed", rotor=self.name, error=str(e))
        if self._nmt_lost is not None and self._loop is not None:
            # out of NMT OPERATIONAL the drive ignores PDOs: the controlword by SDO (off the loop)
            self._loop.run_in_executor(self._sdo, self._sdo_quick_stop)

    def _sdo_quick_stop(self) -> None:
        node = self._node
        if node is None:
            return
        try:
            node.sdo["Controlword"].raw = CW_QUICK_STOP
        except Exception as e:
            log.error("rotor_sdo_quick_stop_failed", rotor=self.name, error=str(e))

    def ready(self) -> bool:
        return self._node is not None and not self._faulted and not self._heartbeat_lost and self._nmt_lost is None

    def stats(self) -> dict[str, Any]:
        return {**self.counts, "frequency_hz": self._hz(self._velocity), "target_hz": abs(self._target) / self._units,
                "state": drive_state(self._statusword), "statusword": self._statusword, "error_code": self._error_code,
                "heartbeat_lost": self._heartbeat_lost, "nmt_lost": self._nmt_lost, "faulted": self._faulted}

    async def close(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        if self._watchdog_on and self._loop is not None:
            # before the heartbeat stops with the task: a clean close must not fault the drive
            await self._loop.run_in_executor(self._sdo, self._watchdog_off)
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        if self._loop is not None:
            await self._loop.run_in_executor(self._sdo, self._shutdown_network)
        self._sdo.shutdown(wait=False)
        log.info("rotor_closed", rotor=self.name, **self.counts)

    def _watchdog_off(self) -> None:
        """0x1016 off (SDO thread), best effort."""
        node = self._node
        if not self._watchdog_on or node is None:
            return
        try:
            node.sdo[0x1016][1].raw = 0
            self._watchdog_on = False
        except Exception as e:
            log.warning("rotor_watchdog_off_failed", rotor=self.name, error=str(e))

    def _brake_to_standstill(self) -> None:
        """Quick stop and wait, bounded, until the drive reports standstill (SDO thread): the
        power stage off on a turning motor lets the magnet coast, and in QUICK STOP ACTIVE
        (option codes 5..8) the drive stays energised until 'disable voltage'."""
        if drive_state(self._statusword) not in ("operation_enabled", "quick_stop_active") and self._velocity == 0:
            return   # never enabled (start-up failed) or already off
        node = self._node
        self._quick_stop()
        o = self.options
        still = max(1.0, 0.02 * self._units)      # |velocity actual| below 0.02 magnet Hz = standstill
        limit_s = min(10.0, 0.5 + 2.0 * abs(self._velocity) / (o.quick_stop_hz_s * self._units))
        t_end = time.monotonic() + limit_s
        while time.monotonic() < t_end:
            try:
                if abs(int(node.sdo["Velocity actual value"].raw)) <= still:
                    return
            except Exception as e:   # a dead bus: nothing more to wait for
                log.warning("rotor_standstill_unknown", rotor=self.name, error=str(e))
                return
            time.sleep(0.01)
        log.error("rotor_no_standstill_on_close", rotor=self.name, waited_s=round(limit_s, 3))

    def _shutdown_network(self) -> None:
        """Brake to standstill, power stage off (disable voltage), NMT pre-operational,
        disconnect (SDO thread)."""
        self._brake_to_standstill()
        node, net = self._node, self._network
        self._node = None
        if node is not None:
            try:
                r = node.rpdo[1]
                r["Controlword"].raw, r["Target velocity"].raw = CW_DISABLE_VOLTAGE, 0
                r.transmit()
                self._watchdog_off()
                node.nmt.send_command(0x80)
            except Exception as e:   # a dead bus must not keep the daemon from closing
                log.warning("rotor_close_failed", rotor=self.name, error=str(e))
        if net is not None:
            try:
                net.disconnect()
            except Exception as e:
                log.warning("rotor_disconnect_failed", rotor=self.name, error=str(e))
        self._network = None

    # -- operator acknowledge: the only fault reset ------------------------------------------------
    async def acknowledge(self) -> None:
        """Reset a drive fault (controlword bit 7) and re-enable at zero velocity."""
        if not self._faulted or self._loop is None or self._node is None:
            return
        self.counts["fault_resets"] += 1
        try:
            await self._loop.run_in_executor(self._sdo, self._reset)
        except _DriveError as e:
            log.error("rotor_fault_reset_failed", rotor=self.name, error=str(e))
            return
        self._faulted = False
        self._error_code = None
        self._held = False
        log.info("rotor_fault_reset", rotor=self.name)
        self._publish()

    def _reset(self) -> None:
        self._send(CW_DISABLE_VOLTAGE, 0)
        self._send(CW_FAULT_RESET, 0)          # the rising edge of bit 7
        self._wait_state(("switch_on_disabled", "ready_to_switch_on"), "fault reset", fault_ends=False)
        self._enable(0)

    # -- from the bus thread (handed to the loop) --------------------------------------------------
    def _on_heartbeat(self, state: int) -> None:
        self.counts["heartbeats"] += 1
        self._t_heartbeat = self.ctx.clock.now()
        if self._heartbeat_lost:
            self._heartbeat_lost = False
            log.info("rotor_heartbeat_back", rotor=self.name, nmt_state=state)
        if state != NMT_OPERATIONAL and self._task is not None and self._nmt_lost is None:
            self._on_nmt_lost(state)

    def _on_nmt_lost(self, state: int) -> None:
        """The drive's heartbeat says it left NMT OPERATIONAL after start-up (a reboot, its own
        communication-error reaction 0x1029, another master's NMT command): it now ignores every
        PDO, the quick stop included, and after a boot-up its PDO mapping and mode are gone.
        HOLD, brake by SDO, and stay not ready: only a restart configures the drive again."""
        name = NMT_STATE_NAMES.get(state, f"0x{state:02X}")
        self._nmt_lost = name
        self._cmd_hz = 0.0
        self._target = 0
        self._quick_stop()
        why = "it rebooted (boot-up) and lost its configuration" if state == 0 else "it ignores PDOs now"
        log.error("rotor_nmt_lost", rotor=self.name, nmt_state=name)
        self.ctx.report_fault(Fault(f"rotor.{self.name}", f"drive node {self.options.node_id} left NMT OPERATIONAL "
                                    f"(now {name}): {why}; restart vistad to configure it again",
                                    FaultLevel.HOLD, self.ctx.clock.now(), {"nmt_state": state, "auto_clear": False}))

    def _on_tpdo(self, statusword: int, velocity: int) -> None:
        self.counts["tpdos"] += 1
        self._velocity = velocity
        self._set_statusword(statusword)

    def _set_statusword(self, sw: int) -> None:
        prev = drive_state(self._statusword)
        self._statusword = sw
        st = drive_state(sw)
        if st in ("fault", "fault_reaction_active"):
            if not self._faulted:
                self._faulted = True
                self.counts["faults"] += 1
                self._target = 0
                self._cmd_hz = 0.0
                assert self._loop is not None
                self._loop.create_task(self._report_drive_fault(sw))
        elif (prev == "operation_enabled" and st != "operation_enabled" and not self._held
              and self._task is not None and (self._busy is None or self._busy.done())):
            self._on_left_enabled(st, sw)

    def _on_left_enabled(self, st: str, sw: int) -> None:
        """The drive left OPERATION ENABLED without being asked and without a fault: the lab's
        emergency stop on its STO input, a limit, the vendor tool. Never re-enable it silently
        at the next command (releasing the emergency stop would spin the magnet up again): a
        sticky HOLD, so that only the operator's resume sends commands (and re-enables) again."""
        self._held = True
        self._cmd_hz = 0.0
        self._target = 0
        self.counts["faults"] += 1
        log.error("rotor_left_enabled", rotor=self.name, state=st, statusword=f"0x{sw:04X}")
        self.ctx.report_fault(Fault(f"rotor.{self.name}", f"drive node {self.options.node_id} left OPERATION ENABLED by "
                                    f"itself (now {st}, statusword 0x{sw:04X}): an emergency stop (STO), a limit or the "
                                    "vendor tool; resume to spin again", FaultLevel.HOLD, self.ctx.clock.now(),
                                    {"statusword": sw, "auto_clear": False}))

    async def _report_drive_fault(self, sw: int) -> None:
        code: int | None = None
        try:
            assert self._loop is not None
            code = await self._loop.run_in_executor(self._sdo, lambda: int(self._node.sdo["Error code"].raw))
        except Exception as e:   # the fault is reported whether or not the code can be read
            log.warning("rotor_error_code_unreadable", rotor=self.name, error=str(e))
        self._error_code = code
        text = f"drive fault 0x{code:04X}" if code is not None else "drive fault (error code unreadable)"
        log.error("rotor_drive_fault", rotor=self.name, error_code=code, statusword=f"0x{sw:04X}")
        self.ctx.report_fault(Fault(f"rotor.{self.name}", f"{text} (statusword 0x{sw:04X}); reset by acknowledge",
                                    FaultLevel.HOLD, self.ctx.clock.now(),
                                    {"error_code": code, "statusword": sw, "auto_clear": False}))

    # -- the spin ------------------------------------------------------------------------------
    def _on_arm(self, arm: Any) -> None:
        self._follow_axis(arm, resend=True)

    def _follow_axis(self, arm: Any, resend: bool) -> None:
        """Follow which way the magnet's physical axis points (see null_rotor: the arm may hold it
        along -spin_axis); a running spin is re-signed, a held or stopped one never restarted."""
        axis = getattr(arm, "magnet_spin_axis", None)
        if axis is None or self._cmd_axis is None:
            return
        d = sum(a * b for a, b in zip(axis, self._cmd_axis))
        flip = -1 if d < 0.0 else 1
        if flip != self._flip:
            self._flip = flip
            if resend and self._cmd_hz > 0.0 and self._target != 0:
                self._apply()

    def _apply(self) -> None:
        """Send the commanded spin to the drive (one PDO; a re-enable runs on the SDO thread)."""
        if not self.ready():
            log.warning("rotor_not_ready", rotor=self.name, faulted=self._faulted, heartbeat_lost=self._heartbeat_lost)
            return
        s = self._cmd_sign * self._flip
        if self._cmd_hz > 0.0:
            self._last_sign = s
        target = int(round(self.options.sign * s * self._cmd_hz * self._units))
        self._target = target
        enabled = drive_state(self._statusword) == "operation_enabled"
        if self._held or not enabled:
            if target == 0:
                return   # nothing to start; the drive stays stopped
            if self._busy is None or self._busy.done():
                assert self._loop is not None
                self._busy = self._loop.run_in_executor(self._sdo, self._reenable, self.counts["holds"])
            return
        self._send(CW_ENABLE_OPERATION, target)
        self._publish()

    def _reenable(self, holds: int) -> None:
        """After a HOLD (quick stop) or a disable: enable again at zero speed (SDO thread); the
        loop then sends the latest target, unless another HOLD came meanwhile."""
        try:
            sw = self._enable(0)
        except _DriveError as e:
            log.error("rotor_enable_failed", rotor=self.name, error=str(e))
            return
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._enabled_again, holds, sw)

    def _enabled_again(self, holds: int, statusword: int) -> None:
        self._set_statusword(statusword)
        if not self.ready():
            return
        if holds != self.counts["holds"]:
            self._quick_stop()   # a HOLD came while enabling: the enable must not undo it
            return
        self._held = False
        self._apply()

    # -- telemetry -------------------------------------------------------------------------------
    def _hz(self, velocity: int) -> float:
        return abs(velocity) / self._units

    def telemetry(self) -> RotorTelemetry:
        v = self._velocity * self.options.sign
        sign = self._last_sign if v == 0 else (1 if v > 0 else -1)
        on = drive_state(self._statusword) == "operation_enabled" and (self._target != 0 or v != 0)
        return RotorTelemetry(t=self.ctx.clock.now(), frequency_hz=self._hz(v), sign=sign, on=on)

    def _publish(self) -> None:
        self.counts["published"] += 1
        self.ctx.bus.publish(topics.ROTOR, self.telemetry())

    def _master_heartbeat(self, now: float) -> None:
        """vistad's heartbeat (NMT state OPERATIONAL), from the control loop on purpose: a hung
        loop stops it, and the drive's watchdog (0x1016) then faults the drive by itself."""
        o = self.options
        if not o.master_heartbeat_ms or self._network is None:
            return
        if self._t_master_hb is not None and now - self._t_master_hb < o.master_heartbeat_ms * 1e-3 - 0.5 / o.publish_hz:
            return
        self._t_master_hb = now
        try:
            self._network.send_message(0x700 + o.master_node_id, [0x05])
        except Exception as e:
            log.warning("rotor_master_heartbeat_failed", rotor=self.name, error=str(e))

    async def _run(self) -> None:
        period = 1.0 / self.options.publish_hz
        clock = self.ctx.clock
        t_next = clock.now()
        while True:
            t_next += period
            await clock.sleep_until(t_next)
            now = clock.now()
            if now - t_next > period:
                t_next = now
            self._master_heartbeat(now)
            if (not self._heartbeat_lost and self._t_heartbeat is not None
                    and now - self._t_heartbeat > self.options.heartbeat_timeout_s):
                self._heartbeat_lost = True
                self._cmd_hz = 0.0
                self._target = 0
                self._quick_stop()   # at once, not only when the daemon's HOLD comes back to us
                log.error("rotor_heartbeat_lost", rotor=self.name, silent_s=round(now - self._t_heartbeat, 3))
                self.ctx.report_fault(Fault(f"rotor.{self.name}", f"heartbeat lost: node {self.options.node_id} silent for "
                                            f"{now - self._t_heartbeat:.2f} s (> {self.options.heartbeat_timeout_s:g} s)",
                                            FaultLevel.HOLD, now, {"auto_clear": False}))
            self._publish()


class _DriveError(Exception):
    """The drive did not follow the state machine (on the SDO thread)."""

    def __init__(self, msg: str, statusword: int) -> None:
        super().__init__(msg)
        self.statusword = statusword


@hookimpl
def vistad_register_rotors() -> list[type]:
    return [Cia402Rotor]
