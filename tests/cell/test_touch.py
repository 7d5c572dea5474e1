"""`vistad cell touch` against the FRI robot-controller emulator (`vistad sim robot`) on loopback."""

from __future__ import annotations

import asyncio
import math
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from vistad.cell.calibrate import read_pairs
from vistad.cli import main
from vistad.clock import LoopClock
from vistad.io import kinematics
from vistad.sim.robot import EmulatorConfig, RobotEmulator

ROOT = Path(__file__).resolve().parents[2]
Q0_DEG = (10.0, 35.0, -5.0, -85.0, 8.0, 55.0, 12.0)
TIP_MM = (0.0, 0.0, 150.0)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class EmulatorThread:
    """The emulator on its own event loop in a thread (touch itself is a blocking CLI)."""

    def __init__(self, cfg: EmulatorConfig) -> None:
        self.cfg = cfg
        self.loop = asyncio.new_event_loop()
        self.emu: RobotEmulator | None = None
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.emu = RobotEmulator(self.cfg, LoopClock())
        self.loop.run_until_complete(self.emu.start())
        self.ready.set()
        self.loop.run_forever()
        self.loop.run_until_complete(self.emu.stop())
        self.loop.close()

    def __enter__(self) -> "EmulatorThread":
        self.thread.start()
        assert self.ready.wait(10.0)
        return self

    def __exit__(self, *exc) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10.0)


def _config(tmp_path: Path, local_port: int, controller_port: int, version: str = "2.7") -> Path:
    text = (ROOT / "etc" / "vistad.toml").read_text()
    text = text.replace('twin = "phantoms/helix/twin.json"', f'twin = "{ROOT / "etc/phantoms/helix/twin.json"}"')
    text = text.replace('registration = "phantoms/helix/registration.json"', f'registration = "{ROOT / "etc/phantoms/helix/registration.json"}"')
    text = text.replace('version = "2.7"\ncontroller_host', f'version = "{version}"\ncontroller_host')
    text = text.replace("controller_port = 30201", f"controller_port = {controller_port}")
    text = text.replace("local_port = 30200", f"local_port = {local_port}")
    text += f"\n[cell]\npointer_tip_mm = [{TIP_MM[0]}, {TIP_MM[1]}, {TIP_MM[2]}]\n"
    cfg = tmp_path / "vistad.toml"
    cfg.write_text(text)
    return cfg


@pytest.mark.parametrize("version", ["2.7", "1.15"])
def test_touch_appends_the_emulators_flange_pose_plus_tool(tmp_path, capsys, version):
    port = _free_udp_port()
    emu_cfg = EmulatorConfig(version=version, period_ms=5, bind_host="127.0.0.1", bind_port=0, client_host="127.0.0.1",
                             client_port=port, q0_deg=Q0_DEG, auto_command=False)
    pts = tmp_path / "pairs.csv"
    with EmulatorThread(emu_cfg) as et:
        cfg = _config(tmp_path, port, et.emu.local_address[1], version)
        assert main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(pts), "--twin", "120.7,-29,-24"]) == 0
        assert main(["cell", "touch", "-c", str(cfg), "--name", "F1", "--points", str(pts),
                     "--fiducials", str(ROOT / "etc/phantoms/helix/fiducials.json")]) == 0
        # a second touch of the same name is refused unless --replace
        assert main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(pts), "--twin", "1,2,3"]) == 2
        assert "already there" in capsys.readouterr().err
        assert main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(pts), "--twin", "120.7,-29,-24",
                     "--replace"]) == 0
    T = kinematics.fk(np.radians(Q0_DEG))        # the emulator's pose (noise 2e-5 rad: ~0.03 mm)
    expected = T[:3, :3] @ np.array(TIP_MM) + T[:3, 3]
    pairs = read_pairs(pts)
    assert pairs.names == ("F1", "F3")
    i = pairs.names.index("F3")
    assert np.linalg.norm(pairs.base_mm[i] - expected) < 0.1, (pairs.base_mm[i], expected)
    assert np.allclose(pairs.twin_mm[i], [120.7, -29.0, -24.0])
    assert np.allclose(pairs.twin_mm[pairs.names.index("F1")], [0.0, -28.99752, -23.99957])
    # the tool offset is applied: 150 mm along the flange z from the flange
    assert math.isclose(float(np.linalg.norm(pairs.base_mm[i] - T[:3, 3])), 150.0, abs_tol=0.1)


def test_touch_without_a_robot_is_one_clear_error(tmp_path, capsys):
    cfg = _config(tmp_path, _free_udp_port(), 30299)
    pts = tmp_path / "pairs.csv"
    rc = main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(pts), "--twin", "1,2,3", "--timeout-s", "0.3"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vistad: error: no FRI monitoring message from 127.0.0.1")
    assert not pts.exists()


def test_touch_needs_the_tool_offset(tmp_path, capsys):
    cfg = _config(tmp_path, _free_udp_port(), 30299)
    cfg.write_text(cfg.read_text().replace("[cell]\npointer_tip_mm", "[cell]\n# pointer_tip_mm"))
    rc = main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(tmp_path / "p.csv"), "--twin", "1,2,3"])
    assert rc == 2 and "[cell] pointer_tip_mm is not set" in capsys.readouterr().err


@pytest.mark.slow   # two CLI processes (~10 s of imports on a loaded machine)
def test_touch_against_the_vistad_sim_robot_command(tmp_path):
    import os
    import subprocess
    import sys

    port, emu_port = _free_udp_port(), _free_udp_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cli = [sys.executable, "-c", "import sys; from vistad.cli import main; sys.exit(main())"]
    robot = subprocess.Popen([*cli, "sim", "robot", "--port", str(port), "--bind", f"127.0.0.1:{emu_port}",
                              "--client", f"127.0.0.1:{port}", "--no-auto-command", "--duration", "60",
                              "--q0-deg", ",".join(str(x) for x in Q0_DEG)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        assert "sending from" in robot.stdout.readline()
        cfg = _config(tmp_path, port, emu_port)
        pts = tmp_path / "pairs.csv"
        r = subprocess.run([*cli, "cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(pts),
                            "--twin", "120.7,-29,-24", "--timeout-s", "5"], capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0, r.stderr
    finally:
        robot.terminate()
        robot.wait(10)
    T = kinematics.fk(np.radians(Q0_DEG))
    expected = T[:3, :3] @ np.array(TIP_MM) + T[:3, 3]
    assert np.linalg.norm(read_pairs(pts).base_mm[0] - expected) < 0.1


def test_append_keeps_a_points_file_with_comments_readable(tmp_path):
    """parse_pairs allows comment and blank lines before the header; appending must keep them
    as they were, not turn the old header into a data row (calibrate could not read the file)."""
    from vistad.cell.touch import append_row

    pts = tmp_path / "pairs.csv"
    pts.write_text("# phantom P2, pointer T1\n\nname,x_twin,y_twin,z_twin,x_base,y_base,z_base\n"
                   "F1,1,2,3,4,5,6\n# re-touched F2 below\nF2,7,8,9,10,11,12\n")
    append_row(pts, "F3", np.array([0.0, 1.0, 2.0]), np.array([3.0, 4.0, 5.0]))
    pairs = read_pairs(pts)
    assert pairs.names == ("F1", "F2", "F3")
    assert pts.read_text().startswith("# phantom P2, pointer T1\n")
    append_row(pts, "F2", np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0]), replace=True)
    pairs = read_pairs(pts)
    assert sorted(pairs.names) == ["F1", "F2", "F3"]
    assert pairs.base_mm[pairs.names.index("F2")].tolist() == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("timeout", ["nan", "-1", "0", "inf"])
def test_touch_bad_timeout_is_one_clear_error(tmp_path, capsys, timeout):
    cfg = _config(tmp_path, _free_udp_port(), 30299)
    rc = main(["cell", "touch", "-c", str(cfg), "--name", "F3", "--points", str(tmp_path / "p.csv"),
               "--twin", "1,2,3", f"--timeout-s={timeout}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("vistad: error: --timeout-s")
