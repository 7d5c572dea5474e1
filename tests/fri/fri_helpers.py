"""Helpers for the FRI tests: a client+emulator pair on 127.0.0.1 ephemeral ports, and a UDP relay
that can delay or drop the client's replies (network latency in virtual time)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any, Callable

from vistad.clock import LoopClock
from vistad.io.fri.client import ClientConfig, FRIApplication, FRIClient
from vistad.io.fri.messages import SessionState
from vistad.sim.robot import EmulatorConfig, RobotEmulator

LOCAL = "127.0.0.1"


class Relay(asyncio.DatagramProtocol):
    """One socket between emulator and client: robot -> client passes at once; client -> robot
    is delayed by ``delay_s`` and every ``drop_every``-th reply is dropped (0 = none)."""

    def __init__(self, client_addr: tuple[str, int]) -> None:
        self.client_addr = client_addr
        self.robot_addr: tuple[str, int] | None = None
        self.delay_s = 0.0
        self.drop_every = 0
        self.replies_seen = 0
        self.replies_raw: list[bytes] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.get_extra_info("sockname")[:2]

    def datagram_received(self, data: bytes, addr) -> None:
        if addr == self.client_addr:
            self.replies_seen += 1
            self.replies_raw.append(data)
            if self.drop_every and self.replies_seen % self.drop_every == 0:
                return
            if self.robot_addr is None:
                return
            if self.delay_s > 0:
                asyncio.get_running_loop().call_later(self.delay_s, self._to_robot, data)
            else:
                self._to_robot(data)
        else:
            self.robot_addr = addr
            self.transport.sendto(data, self.client_addr)

    def _to_robot(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, self.robot_addr)


class RecordingApp(FRIApplication):
    """Records state changes and cycles; ``command_fn(state)`` supplies COMMANDING_ACTIVE commands."""

    def __init__(self, command_fn: Callable[[Any], Any] | None = None) -> None:
        self.transitions: list[tuple[SessionState, SessionState]] = []
        self.command_fn = command_fn
        self.command_calls = 0
        self.cycles = 0

    def on_state_change(self, old, new, state) -> None:
        self.transitions.append((old, new))

    def command(self, state):
        self.command_calls += 1
        return None if self.command_fn is None else self.command_fn(state)

    def on_cycle(self, state, reply) -> None:
        self.cycles += 1


@dataclass
class Pair:
    client: FRIClient
    emu: RobotEmulator
    app: RecordingApp
    faults: list[tuple[str, dict]] = field(default_factory=list)
    relay: Relay | None = None
    clock: LoopClock = field(default_factory=LoopClock)

    async def close(self) -> None:
        await self.emu.stop()
        await self.client.close()
        if self.relay is not None and self.relay.transport is not None:
            self.relay.transport.close()

    def fault_reasons(self) -> list[str]:
        return [r for r, _ in self.faults]


async def make_pair(version: str = "2.7", period_ms: int = 5, *, relay: bool = False, app: RecordingApp | None = None,
                    client_kw: dict | None = None, **emu_kw) -> Pair:
    """Client on an ephemeral port, emulator on another (optionally through a :class:`Relay`)."""
    clock = LoopClock()
    app = app or RecordingApp()
    faults: list[tuple[str, dict]] = []
    ckw = dict(version=version, local_host=LOCAL, local_port=0, controller_host=LOCAL, controller_port=None)
    ckw.update(client_kw or {})
    client = FRIClient(ClientConfig(**ckw), clock, app, on_fault=lambda r, d: faults.append((r, d)))
    await client.start()
    client_addr = client.local_address
    rel = None
    target = client_addr
    if relay:
        loop = asyncio.get_running_loop()
        _, rel = await loop.create_datagram_endpoint(lambda: Relay(client_addr), local_addr=(LOCAL, 0))
        target = rel.address
    emu_kw.setdefault("record_replies", 5000)
    emu = RobotEmulator(EmulatorConfig(version=version, period_ms=period_ms, client_host=target[0],
                                       client_port=target[1], **emu_kw), clock)
    await emu.start()
    return Pair(client, emu, app, faults, rel, clock)


async def wait_for(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.001) -> bool:
    """Poll ``pred`` every ``step_s`` (loop time) until true or ``timeout_s`` passed."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred():
        if loop.time() >= end:
            return False
        await asyncio.sleep(step_s)
    return True
