"""``vistad cell touch``: one point pair from the arm itself.

The arm is in MONITORING (hand-guided, the pointer tool's tip on the point). ONE FRI monitoring
message gives the measured joints; the flange pose is their forward kinematics
(:func:`vistad.io.kinematics.fk`, base = ``lbr_link_0``, flange = ``lbr_link_ee``) and the tip
is ``T_base_flange @ pointer_tip_mm`` (the ``[cell] pointer_tip_mm`` offset, flange frame).
The message is read on the ``[output.fri]`` address (``local_host:local_port``), only from
``controller_host`` (and ``controller_port`` when set), decoded with the FRI codec and checked
(finite joints inside the mechanical ranges) before it is used. No reply is sent: a monitoring
controller keeps sending whether or not the client answers, and nothing here can command motion.

The row (name, the twin half from ``--twin`` or the fiducials file, the base half from the
arm) is appended to PAIRS.csv atomically: the file is rewritten whole into a temporary file
and renamed over the old one, so it is never half-written.
"""

from __future__ import annotations

import csv
import math
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vistad.cell.calibrate import COLUMNS, parse_pairs, write_atomic
from vistad.errors import InputError
from vistad.io import kinematics
from vistad.io.fri.codec import CodecError, decode_monitoring
from vistad.io.fri.messages import SessionState

_MONITORING = (SessionState.MONITORING_WAIT, SessionState.MONITORING_READY)
_COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)


@dataclass(frozen=True)
class Touch:
    """What one monitoring message said: joints (rad), the flange pose and the tip (base mm)."""

    q_rad: tuple[float, ...]
    flange: np.ndarray          # 4x4, base frame, mm
    tip_mm: np.ndarray          # (3,), base frame
    session_state: SessionState


def read_flange(version: str, local: tuple[str, int], controller_host: str, controller_port: int | None,
                timeout_s: float = 2.0) -> tuple[tuple[float, ...], SessionState]:
    """Measured joints from the first valid monitoring message from the controller (blocking).

    Raises InputError when nothing valid arrives within ``timeout_s`` or the arm is commanding.
    """
    try:
        controller_ip = socket.gethostbyname(controller_host)
    except OSError:
        raise InputError(f"[output.fri] controller_host = {controller_host!r}: cannot resolve it") from None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        try:
            sock.bind(local)
        except OSError as e:
            raise InputError(f"cannot listen for FRI on {local[0]}:{local[1]} ({e.strerror}): is vistad running on it?") from None
        deadline = time.monotonic() + timeout_s
        last = "no datagram"
        while True:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise InputError(f"no FRI monitoring message from {controller_host} on {local[0]}:{local[1]} within "
                                 f"{timeout_s:g} s ({last}): is the robot application's FRI session open toward this PC?")
            sock.settimeout(left)
            try:
                data, addr = sock.recvfrom(2048)
            except socket.timeout:
                continue
            if addr[0] != controller_ip or (controller_port and addr[1] != controller_port):
                last = f"ignored datagrams from {addr[0]}:{addr[1]}"
                continue
            try:
                msg = decode_monitoring(data, version)
            except CodecError as e:
                last = f"undecodable datagram ({e})"
                continue
            state = msg.session_state
            if state in _COMMANDING:
                raise InputError(f"the arm is {state.name}: touch reads the pose in MONITORING "
                                 "(hand guiding), with no FRI motion overlay running")
            md = msg.monitor_data
            q = None if md is None else md.measured_joint_position
            if state not in _MONITORING or q is None:
                last = f"a message in {state.name} without measured joints" if q is None else f"a message in {state.name}"
                continue
            if len(q) != kinematics.N_JOINTS or not all(math.isfinite(x) for x in q):
                last = "a message with non-finite joints"
                continue
            rng = np.radians(kinematics.JOINT_RANGE_DEG)
            if np.any(np.abs(np.asarray(q)) > rng + 1e-6):
                last = "a message with joints outside the mechanical ranges"
                continue
            return tuple(float(x) for x in q), state
    finally:
        sock.close()


def touch_point(q_rad: tuple[float, ...], tip_mm: np.ndarray, state: SessionState = SessionState.MONITORING_READY) -> Touch:
    T = kinematics.fk(q_rad)
    tip = T[:3, :3] @ np.asarray(tip_mm, dtype=float) + T[:3, 3]
    return Touch(tuple(q_rad), T, tip, state)


def append_row(path: str | Path, name: str, twin_mm: np.ndarray, base_mm: np.ndarray, replace: bool = False) -> None:
    """Add (or with ``replace``, overwrite) the row ``name`` in PAIRS.csv, atomically."""
    path = Path(path)
    header = ",".join(COLUMNS) + "\n"
    lines: list[str] = []
    if path.exists():
        try:
            text = path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{path}: cannot read points file ({e})") from None
        pairs = parse_pairs(text, str(path))   # refuse to append to a file calibrate could not read
        if name in pairs.names and not replace:
            raise InputError(f"{path}: point {name!r} is already there; pass --replace to touch it again")
        # keep every line as it was (comments and blank lines before the header included, as
        # parse_pairs allows them), less the row being replaced
        lines = [ln if ln.endswith("\n") else ln + "\n" for ln in text.splitlines(keepends=True)]
        seen_header = False
        kept: list[str] = []
        for ln in lines:
            cells = next(csv.reader([ln]), [])
            data = bool(cells) and any(c.strip() for c in cells) and not cells[0].lstrip().startswith("#")
            if data and not seen_header:
                seen_header = True
            elif data and cells[0].strip() == name:
                continue
            kept.append(ln)
        header = ""
        lines = kept
    row = ",".join([name, *(f"{float(x):.4f}" for x in twin_mm), *(f"{float(x):.4f}" for x in base_mm)]) + "\n"
    write_atomic(path, header + "".join(lines) + row)
