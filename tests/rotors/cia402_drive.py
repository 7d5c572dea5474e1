"""A simulated CiA 402 velocity drive on python-can's virtual bus (canopen LocalNode): real SDO,
PDO, NMT and heartbeat frames. Its state machine follows the controlword from RPDO1; its
velocity ramps toward the target at the profile acceleration; TPDO1 (statusword + velocity
actual) goes out every tick. Faults and silence are injected by the tests."""

from __future__ import annotations

import threading
import time

import canopen

from vistad.plugins.rotors.cia402 import build_object_dictionary

SW = {"switch_on_disabled": 0x0040, "ready_to_switch_on": 0x0021, "switched_on": 0x0023,
      "operation_enabled": 0x0027, "quick_stop_active": 0x0007, "fault": 0x0008}


class SimDrive:
    def __init__(self, channel: str, node_id: int = 1, tick_s: float = 0.005) -> None:
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.LocalNode(node_id, build_object_dictionary())
        self.network.add_node(self.node)
        self.state = "switch_on_disabled"
        self.velocity = 0.0
        self.target = 0
        self.controlword = 0
        self.error_code = 0
        self.tick_s = tick_s
        self.silent = False
        self.received: list[tuple[int, int]] = []
        self.sdo_controlwords: list[int] = []
        self.velocity_at: list[float] = []       # the motor's velocity when each controlword came
        self.reset_delay_s = 0.0
        # 0x605A: 1..4 = brake, then SWITCH ON DISABLED (EPOS4's default is 2); 5..8 = brake and
        # stay in QUICK STOP ACTIVE, from where enable operation (transition 16) runs again
        self.quick_stop_option = 6
        self._watched: tuple[int, float] | None = None   # 0x1016: (master node id, timeout s)
        self._t_master: float | None = None              # monitoring starts at the first heartbeat
        self._reset_at: float | None = None
        self._configured = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._store_status()
        self.node.nmt.state = "PRE-OPERATIONAL"
        self.node.add_write_callback(self._on_sdo_write)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _store_status(self) -> None:
        self.node.sdo["Statusword"].raw = SW[self.state]
        self.node.sdo["Error code"].raw = self.error_code
        self.node.sdo["Velocity actual value"].raw = int(round(self.velocity))

    def _on_rpdo(self, m) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return                                      # CiA 301: no PDOs outside OPERATIONAL
        self._controlword(int(m["Controlword"].raw), int(m["Target velocity"].raw))

    def _on_master_heartbeat(self, can_id, data, timestamp) -> None:
        self._t_master = time.monotonic()

    def _on_sdo_write(self, index, subindex, od, data) -> None:
        if index == 0x1016 and subindex == 1:       # consumer heartbeat: node id << 16 | time ms
            v = int.from_bytes(data, "little")
            if self._watched is not None:
                self.network.unsubscribe(0x700 + self._watched[0], self._on_master_heartbeat)
            self._watched, self._t_master = ((v >> 16) & 0x7F, (v & 0xFFFF) * 1e-3), None
            if self._watched[1] > 0:
                self.network.subscribe(0x700 + self._watched[0], self._on_master_heartbeat)
            else:
                self._watched = None
        if index == 0x6040:                             # the controlword by SDO (works in PRE-OPERATIONAL)
            self.sdo_controlwords.append(int.from_bytes(data, "little"))
            self._controlword(int.from_bytes(data, "little"), None)

    def _controlword(self, cw: int, target: int | None) -> None:
        with self._lock:
            self.received.append((cw, self.target if target is None else target))
            self.velocity_at.append(self.velocity)
            prev, self.controlword = self.controlword, cw
            if target is not None:
                self.target = target
            st = self.state
            if st == "fault":
                if cw & 0x80 and not prev & 0x80:
                    if self.reset_delay_s > 0.0:       # a real drive clears it a cycle or more later
                        self._reset_at = time.monotonic() + self.reset_delay_s
                    else:
                        self.state, self.error_code = "switch_on_disabled", 0
            elif cw & 0x0002 == 0:                         # disable voltage
                self.state = "switch_on_disabled"
            elif cw & 0x0007 == 0x0002 or (cw & 0x0004 == 0 and st in ("operation_enabled", "quick_stop_active")):
                self.state = "quick_stop_active" if st in ("operation_enabled", "quick_stop_active") else "switch_on_disabled"
            elif cw & 0x000F == 0x0006 and st in ("switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled"):
                self.state = "ready_to_switch_on"               # transitions 2, 6, 8 (ignored in QUICK STOP ACTIVE)
            elif cw & 0x000F == 0x0007 and st in ("ready_to_switch_on", "operation_enabled", "switched_on"):
                self.state = "switched_on"
            elif cw & 0x000F == 0x000F and (st in ("switched_on", "operation_enabled")
                                            or st == "quick_stop_active" and self.quick_stop_option >= 5):   # transition 16
                self.state = "operation_enabled"
            self._store_status()

    def inject_fault(self, code: int) -> None:
        with self._lock:
            self.state, self.error_code = "fault", code
            self._store_status()

    def drop_to(self, state: str) -> None:
        """The drive leaves OPERATION ENABLED on its own, without a fault (the lab's emergency
        stop on STO, a limit switch, the vendor tool)."""
        with self._lock:
            self.state = state
            self._store_status()

    def go_silent(self) -> None:
        """The drive stops talking (power lost, cable cut): no heartbeat, no PDOs."""
        self.silent = True
        self.node.nmt.stop_heartbeat()

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.tick_s):
            now = time.monotonic()
            dt, last = now - last, now
            if not self._configured and self.node.nmt.state == "OPERATIONAL":
                self.node.tpdo.read(from_od=False)
                self.node.rpdo.read(from_od=False)
                self.node.rpdo[1].add_callback(self._on_rpdo)
                self._configured = True
            with self._lock:
                w, tm = self._watched, self._t_master
                if w is not None and tm is not None and now - tm > w[1] and self.state not in ("fault", "switch_on_disabled"):
                    self._t_master = None                   # 0x6007 = 1: heartbeat consumer timeout -> FAULT
                    if self.node.sdo[0x6007].raw == 1:
                        self.state, self.error_code = "fault", 0x8130   # CiA 301 EMCY: life guard / heartbeat error
                if self._reset_at is not None and now >= self._reset_at and self.state == "fault":
                    self.state, self.error_code, self._reset_at = "switch_on_disabled", 0, None
                acc = self.node.sdo["Profile acceleration"].raw or 1
                if self.state == "operation_enabled":
                    goal = self.target
                elif self.state == "quick_stop_active":
                    goal, acc = 0, self.node.sdo["Quick stop deceleration"].raw or acc
                else:
                    goal, self.velocity = 0, 0.0
                step = acc * dt
                self.velocity = goal if abs(goal - self.velocity) <= step else self.velocity + (step if goal > self.velocity else -step)
                if self.state == "quick_stop_active" and self.velocity == 0 and self.quick_stop_option < 5:
                    self.state = "switch_on_disabled"
                self._store_status()
                if self._configured and not self.silent and self.node.nmt.state == "OPERATIONAL":
                    t = self.node.tpdo[1]
                    t["Statusword"].raw = SW[self.state]
                    t["Velocity actual value"].raw = int(round(self.velocity))
                    t.transmit()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2.0)
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()
