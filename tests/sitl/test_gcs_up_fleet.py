"""A bigger fleet end to end, cheaply: ``hullwatch-gcs up --lockstep`` with 6 UAVs on the ring
graph of ``examples/fleet-20x10.toml`` tracking its 10 vessels for 20 s of fleet time. Every
companion steps every k, fuses with exactly its two ring neighbours at every step, and each
step's DEKF message carries all 10 vessels (M = 10 on the wire)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import read_jsonl
from sim_testkit import free_port_block, free_ports

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(120)]

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "fleet-20x10.toml"
VEHICLES = 6
DURATION_S = 20.0


def test_six_uavs_ten_vessels_ring_lockstep(tmp_path: Path) -> None:
    gcs, command = free_ports(2)
    directory = tmp_path / "run"
    argv = [
        sys.executable, "-m", "gcs", "up", "--no-monitor", "--no-figures", "--lockstep",
        "--scenario", str(EXAMPLE), "--vehicles", str(VEHICLES),
        "--duration", str(DURATION_S), "--record", str(directory),
        "--companion-port", str(free_port_block(VEHICLES)), "--gcs-port", str(gcs),
        "--command-port", str(command),
        "--zenoh-port", str(free_port_block(VEHICLES + 1, 1, socket.SOCK_STREAM)),
    ]  # fmt: skip
    popen = subprocess.Popen(
        argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
    )  # fmt: skip
    try:
        out, err = popen.communicate(timeout=100)
    finally:
        if popen.poll() is None:
            os.killpg(popen.pid, signal.SIGKILL)
            popen.communicate(timeout=10)
    assert popen.returncode == 0, f"stdout:\n{out}\nstderr:\n{err}"
    steps = round(DURATION_S / 0.1)
    for sysid in range(1, VEHICLES + 1):
        ring = {sysid % VEHICLES + 1, (sysid - 2) % VEHICLES + 1}
        rows = read_jsonl(directory / f"companion-{sysid}.jsonl")
        ks = [r["k"] for r in rows]
        assert ks == list(range(len(ks))) and len(ks) >= steps, "lockstep: no step skipped"
        for r in rows:
            assert set(r["neighbours"]) == ring, (sysid, r["k"], r["neighbours"])
            assert {f["sysid"] for f in r["fused"]} == ring | {sysid}, (sysid, r["k"])
            assert [t["id"] for t in r["fused"][0]["targets"]] == list(range(1, 11))
