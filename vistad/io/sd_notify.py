"""The systemd notify protocol (sd_notify(3)), without libsystemd.

systemd passes ``NOTIFY_SOCKET`` to a ``Type=notify`` service: the path of a unix datagram
socket, or ``@name`` for one in the abstract namespace. A message is one datagram of
newline-separated ``KEY=VALUE`` assignments (``READY=1``, ``STATUS=...``, ``WATCHDOG=1``,
``RELOADING=1`` with ``MONOTONIC_USEC=``, ``STOPPING=1``). When ``NOTIFY_SOCKET`` is unset
(a plain shell, the tests of other areas) every call is a no-op.

Sending never blocks: the socket is non-blocking and a datagram the manager cannot take at once
is dropped and counted (systemd's socket has a deep queue; a dropped STATUS is harmless, a
dropped WATCHDOG is retried at the next half-interval).

``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, when set, naming this process) gives the watchdog
interval; :func:`watchdog_interval_s` reads it.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping

import structlog

log = structlog.get_logger(__name__)


def monotonic_usec() -> int:
    """CLOCK_MONOTONIC in microseconds, as ``MONOTONIC_USEC=`` requires.

    This is the kernel clock systemd compares against, not the daemon's injected clock (which
    is virtual in tests), so it is read here directly.
    """
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


def socket_address(value: str | None) -> str | bytes | None:
    """The ``sendto`` address for a ``NOTIFY_SOCKET`` value: a path, or ``b"\\0name"`` for an
    abstract socket written ``@name``. None when unset or not a unix socket we can use."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    # systemd >= 254 also passes vsock:CID:PORT for VMs; vistad runs on the host, so say so once
    log.warning("sd_notify_unsupported_socket", notify_socket=value)
    return None


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd expects pings against (``WATCHDOG_USEC``), or None.

    None when unset, malformed, zero, or when ``WATCHDOG_PID`` names another process (the
    variable was inherited, not meant for us).
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("sd_notify_bad_watchdog_usec", value=usec)
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """Sends sd_notify messages to ``NOTIFY_SOCKET`` (or to ``address`` when given).

    ``sent`` counts delivered datagrams, ``dropped`` those the socket refused.
    """

    def __init__(self, address: str | None = None, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        raw = address if address is not None else env.get("NOTIFY_SOCKET")
        self.address = socket_address(raw)
        self.sent = 0
        self.dropped = 0
        self._sock: socket.socket | None = None
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, **fields: str | int) -> bool:
        """Send one message with the given assignments (keys as systemd spells them, e.g.
        ``READY=1`` is ``notify(READY=1)``); order is kept. True if delivered."""
        if self._sock is None:
            return False
        lines = []
        for key, value in fields.items():
            text = str(value)
            if key == "STATUS":
                text = " ".join(text.split())  # one line: a newline would start a new assignment
            lines.append(f"{key}={text}")
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
            return False
        except OSError as e:  # manager gone (ECONNREFUSED, ENOENT): keep running, say it once per kind
            self.dropped += 1
            if self.dropped == 1:
                log.warning("sd_notify_failed", error=e.strerror or repr(e))
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(READY=1, **({"STATUS": status} if status else {}))

    def status(self, status: str) -> bool:
        return self.notify(STATUS=status)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def reloading(self, status: str | None = None) -> bool:
        return self.notify(RELOADING=1, MONOTONIC_USEC=monotonic_usec(), **({"STATUS": status} if status else {}))

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(STOPPING=1, **({"STATUS": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
