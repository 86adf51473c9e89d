"""hullwatch-sim's command line: bad input exits 2 with one line; SIGINT/SIGTERM stop cleanly
with the records flushed; --duration stops by itself."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sim_testkit import REPO, companion_client, free_ports, start_sim

from vehicle_sim.cli import main

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


@pytest.mark.parametrize(
    "argv",
    [
        ["--vehicles", "0"],
        ["--vehicles", "x"],
        ["--speedup", "-1"],
        ["--speedup", "nan"],
        ["--speedup", "2", "--lockstep"],
        ["--case", "sync", "--scenario", "x.toml"],
        ["--home", "100,0,0"],
        ["--home", "1,2"],
        ["--gcs-bind", "nope"],
        ["--zenoh-listen", "not-an-endpoint"],
        ["--no-such-flag"],
        ["--lockstep", "--no-zenoh"],
        ["--vehicles", "3", "--host", "10.0.0.2,10.0.0.3"],  # neither one nor one per vehicle
        ["--host", "10.0.0.2,,10.0.0.3"],
    ],
)
def test_bad_flags_exit_2_with_one_line(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hullwatch-sim: error:")


def test_bad_scenario_and_key_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "s.toml"
    bad.write_text("no_such_key = 1\n")
    assert main(["--scenario", str(bad), "--no-zenoh"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_key" in err[0]
    key = tmp_path / "k"
    key.write_bytes(b"short")
    assert main(["--signing-key", str(key), "--no-zenoh"]) == 2
    assert "32" in capsys.readouterr().err


def test_port_in_use_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        port = s.getsockname()[1]
        code = main(["--no-zenoh", "--gcs-bind", f"127.0.0.1:{port}", "--companion-bind-port", "0"])
    finally:
        s.close()
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "in use" in err[0].lower()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly_and_flushes_truth(tmp_path: Path, sig: signal.Signals) -> None:
    sim = start_sim(vehicles=2, speedup=20.0, extra=["--record", str(tmp_path)])
    c = companion_client(sim, 0)
    try:
        c.collect(sysid=1, sim_s=3.0)
    finally:
        c.close()
    sim.proc.send_signal(sig)
    code = sim.proc.wait(timeout=10)
    out = sim.stop()
    assert code == 0, out
    assert "stopped at" in out and "Traceback" not in out
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    assert len(lines) >= 30
    last = json.loads(lines[-1])  # the last line is complete
    assert last["t_s"] == pytest.approx((len(lines) - 1) * 0.1)


def test_duration_stops_by_itself(tmp_path: Path) -> None:
    gcs_bind, gcs_target, comp = free_ports(3)
    started = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable, "-m", "vehicle_sim", "--vehicles", "1", "--no-zenoh",
            "--speedup", "50", "--duration", "20", "--record", str(tmp_path),
            "--gcs-bind", f"127.0.0.1:{gcs_bind}", "--gcs-target", f"127.0.0.1:{gcs_target}",
            "--companion-port", str(comp), "--companion-bind-port", "0", "--start", "ground",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert time.monotonic() - started < 10
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    assert len(lines) == 201  # t = 0 … 20 s every 0.1 s
    assert "vehicle sysid 1: companion udpin:127.0.0.1:" in proc.stdout


def test_one_companion_host_per_vehicle(capsys: pytest.CaptureFixture[str]) -> None:
    """Companions on other machines: vehicle i sends to the i-th host, from every interface;
    loopback companions keep a loopback source."""
    argv = ["--vehicles", "3", "--companion-port", "14540", "--companion-bind-port", "0"]
    assert main([*argv, "--host", "10.0.0.2,10.0.0.3,10.0.0.3", "--check-config"]) == 0
    out = capsys.readouterr().out
    assert "sysid 1: would send to companion udpin:10.0.0.2:14540 (from 0.0.0.0:0)" in out
    assert "sysid 2: would send to companion udpin:10.0.0.3:14541 (from 0.0.0.0:0)" in out
    assert "sysid 3: would send to companion udpin:10.0.0.3:14542 (from 0.0.0.0:0)" in out
    assert main([*argv, "--check-config"]) == 0
    out = capsys.readouterr().out
    assert "sysid 3: would send to companion udpin:127.0.0.1:14542 (from 127.0.0.1:0)" in out
    assert main([*argv, "--host", "10.0.0.2", "--companion-bind-host", "10.0.0.1",
                 "--check-config"]) == 0  # fmt: skip
    assert "sysid 2: would send to companion udpin:10.0.0.2:14541 (from 10.0.0.1:0)" in (
        capsys.readouterr().out
    )
