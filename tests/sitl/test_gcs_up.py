"""End to end: ``hullwatch-gcs up --no-monitor --lockstep`` for 60 s of
fleet time on free loopback ports, then the run folder: every file exists and parses, the
metrics agree with ``report`` and with an independent reading of the records, ``replay``
reproduces the estimates, the tlog holds every vehicle's heartbeats; SIGTERM ends an
open-ended run cleanly; a port in use is one line and a non-zero exit. Every wait is bounded
and every process is stopped on teardown."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import read_jsonl, run_data_from_records
from sim_testkit import free_port_block, free_ports

from estimator.core.scenario import paper_scenario
from gcs.metrics import compute_run_metrics

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(180)]

REPO = Path(__file__).resolve().parents[2]
VEHICLES = 3
DURATION_S = 60.0


def _port_args() -> list[str]:
    gcs, command = free_ports(2)
    return [
        "--companion-port", str(free_port_block(VEHICLES)),
        "--gcs-port", str(gcs),
        "--command-port", str(command),
        "--zenoh-port", str(free_port_block(VEHICLES + 1, 1, socket.SOCK_STREAM)),
    ]  # fmt: skip


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


@dataclass
class Up:
    popen: subprocess.Popen[str]
    directory: Path
    children: list[int]

    def wait(self, wall_s: float) -> tuple[int, str, str]:
        try:
            out, err = self.popen.communicate(timeout=wall_s)
        except subprocess.TimeoutExpired:
            self.terminate()
            raise AssertionError(f"`up` did not finish within {wall_s} s") from None
        return self.popen.returncode, out, err

    def terminate(self) -> None:
        """Stop `up` and anything it started (its children run in their own sessions)."""
        self.children = sorted(set(self.children) | set(_children(self.popen.pid)))
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.communicate(timeout=10)
        for pid in self.children:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def _start_up(directory: Path, *extra: str, ports: list[str] | None = None) -> Up:
    argv = [sys.executable, "-m", "gcs", "up", "--no-monitor", "--record", str(directory),
            *(ports or _port_args()), *extra]  # fmt: skip
    popen = subprocess.Popen(
        argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
    )  # fmt: skip
    return Up(popen, directory, [])


def _gcs(*args: str, wall_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gcs", *args], cwd=REPO, capture_output=True, text=True,
        timeout=wall_s,
    )  # fmt: skip


@pytest.fixture(scope="module")
def up_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str, str]]:
    directory = tmp_path_factory.mktemp("up") / "run"
    up = _start_up(directory, "--lockstep", "--duration", str(DURATION_S))
    try:
        # Record the process tree while it runs, to check nothing outlives `up`.
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and up.popen.poll() is None:
            up.children = sorted(set(up.children) | set(_children(up.popen.pid)))
            if len(up.children) >= VEHICLES + 2:  # companions, recorder, simulator
                break
            time.sleep(0.1)
        code, out, err = up.wait(120)
        assert code == 0, f"exit {code}\nstdout:\n{out}\nstderr:\n{err}"
        assert not [p for p in up.children if _alive(p)], "processes outlived `up`"
        yield directory, out, err
    finally:
        up.terminate()


def test_run_folder_files_exist_and_parse(up_run: tuple[Path, str, str]) -> None:
    directory, out, _err = up_run
    assert f"run folder: {directory}" in out
    for name in ("mavlink.tlog", "truth.jsonl", "status.jsonl", "metrics.json", "run.json",
                 "sim.log", "record.log"):  # fmt: skip
        assert (directory / name).is_file(), name
        assert (directory / name).stat().st_size > 0, name
    assert list(directory.glob("*.png")), "no figures"
    assert not [p for p in directory.iterdir() if p.is_dir()], "the run folder must be flat"
    dt = 0.1
    steps = round(DURATION_S / dt)
    truth = read_jsonl(directory / "truth.jsonl")
    assert len(truth) >= steps
    for sysid in range(1, VEHICLES + 1):
        assert (directory / f"companion-{sysid}.log").is_file()
        lines = read_jsonl(directory / f"companion-{sysid}.jsonl")
        assert {x["sysid"] for x in lines} == {sysid}
        ks = [x["k"] for x in lines]
        assert ks == list(range(ks[0], ks[0] + len(ks))), "lockstep: no step skipped"
        assert ks[0] == 0 and len(ks) >= steps
    status = read_jsonl(directory / "status.jsonl")
    assert {x["sysid"] for x in status} == set(range(1, VEHICLES + 1))
    manifest = json.loads((directory / "run.json").read_text())
    assert manifest["wall_s"] > 0
    assert set(manifest["exit_codes"].values()) == {0}, manifest["exit_codes"]
    metrics = json.loads((directory / "metrics.json").read_text())
    (run,) = metrics["runs"]
    assert run["trackers"] == VEHICLES and run["seeds"] == 1 and run["case"] == "spread"


def test_metrics_agree_with_report_and_an_independent_reading(
    up_run: tuple[Path, str, str], tmp_path: Path
) -> None:
    directory, _out, _err = up_run
    written = json.loads((directory / "metrics.json").read_text())
    result = _gcs("report", str(directory), "--out", str(tmp_path), "--no-figures")
    assert result.returncode == 0, result.stderr
    again = json.loads((tmp_path / "metrics.json").read_text())
    assert again["runs"] == written["runs"]
    # The companion tests' own reader of the same records, through the batch definitions.
    scenario = paper_scenario("spread", VEHICLES, initial_state="paper_safe")
    independent = compute_run_metrics(
        run_data_from_records(directory, scenario, range(1, VEHICLES + 1))
    )
    (run,) = written["runs"]
    for key in ("position_rmse_m", "horizontal_rmse_m", "path_error_m", "phase_error_deg"):
        for sub, value in run[key].items():
            assert value == pytest.approx(independent[key][sub], rel=1e-12, abs=1e-12), (key, sub)
    for key in ("final_position_rmse_m", "targets_inside_fraction", "max_surge_mps",
                "min_separation_m"):  # fmt: skip
        assert run[key] == pytest.approx(independent[key], rel=1e-12), key
    # A 60 s run is past the transient: the filter has converged and the circle holds them.
    assert run["position_rmse_m"]["t50_200"] < 20.0
    assert run["targets_inside_fraction"] > 0.9


def test_replay_reproduces_the_estimates(up_run: tuple[Path, str, str]) -> None:
    directory, _out, _err = up_run
    result = _gcs("replay", str(directory))
    assert result.returncode == 0, result.stdout + result.stderr
    lines = [x for x in result.stdout.splitlines() if x.startswith("companion ")]
    assert len(lines) == VEHICLES, result.stdout
    for line in lines:
        steps = int(re.search(r": (\d+) steps", line).group(1))  # type: ignore[union-attr]
        deviation = float(re.search(r"max estimate deviation (\S+)", line).group(1))  # type: ignore[union-attr]
        assert steps >= round(DURATION_S / 0.1) and deviation <= 1e-9, line


_PROGRESS = re.compile(r"t (\d+) s; engaged (\d+)/(\d+) \(.*\); RMSE so far (\S+)")


def test_progress_lines_and_step_figures(up_run: tuple[Path, str, str]) -> None:
    """--no-monitor: a line every 10 s of fleet time; the summary and metrics.json carry each
    companion's steps, missed steps (none in lockstep) and steps fused without every peer."""
    directory, out, err = up_run
    lines = [m for line in err.splitlines() if (m := _PROGRESS.search(line))]
    times = [int(m.group(1)) for m in lines]
    assert times == sorted(times) and len(set(t // 10 for t in times)) >= 4, err
    assert max(times) >= DURATION_S - 10
    last = lines[-1]
    assert int(last.group(2)) == VEHICLES == int(last.group(3)), last.group(0)
    assert float(last.group(4).rstrip("m")) < 50.0, last.group(0)  # a number, converging
    metrics = json.loads((directory / "metrics.json").read_text())
    steps = metrics["companion_steps"]
    assert set(steps) == {str(s) for s in range(1, VEHICLES + 1)}
    for figures in steps.values():
        assert figures["steps"] >= round(DURATION_S / 0.1) and figures["missed_steps"] == 0
        assert figures["fused_partial"] >= 0
    assert metrics["pace"] == "lockstep" and metrics["pace_warning"] is None
    summary = next(line for line in out.splitlines() if line.startswith("companions: "))
    for s in range(1, VEHICLES + 1):
        assert f"{s}: {steps[str(s)]['steps']} steps, missed 0 (0.0%)" in summary, summary
    assert not [line for line in err.splitlines() if "more than this machine sustains" in line]


def test_free_running_speedup_reports_its_figures(tmp_path: Path) -> None:
    """A free-running run at a high speedup: the figures appear, and the warning appears
    exactly when a companion missed more than 5% of its steps (not a rate: the machine's load
    decides which)."""
    directory = tmp_path / "fast"
    up = _start_up(directory, "--speedup", "20", "--duration", "40", "--no-figures")
    try:
        code, out, err = up.wait(120)
    finally:
        up.terminate()
    assert code == 0, f"stdout:\n{out}\nstderr:\n{err}"
    metrics = json.loads((directory / "metrics.json").read_text())
    steps = metrics["companion_steps"]
    assert set(steps) == {str(s) for s in range(1, VEHICLES + 1)}, steps
    assert metrics["pace"] == "speedup 20"
    worst = max(steps.items(), key=lambda item: item[1]["missed_fraction"])
    warned = [line for line in err.splitlines() if "more than this machine sustains" in line]
    if worst[1]["missed_fraction"] > 0.05:
        assert len(warned) == 1 and metrics["pace_warning"], err
        assert f"companion {worst[0]} missed {worst[1]['missed_steps']} of" in warned[0]
    else:
        assert not warned and metrics["pace_warning"] is None, err
    assert any(line.startswith("companions: ") and "fused without every peer" in line
               for line in out.splitlines()), out  # fmt: skip


def test_tlog_holds_heartbeats_of_every_vehicle(up_run: tuple[Path, str, str]) -> None:
    directory, _out, _err = up_run
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(directory / "mavlink.tlog"))
    heartbeats: dict[int, int] = {}
    stamps = []
    while (msg := log.recv_match()) is not None:
        if msg.get_type() == "HEARTBEAT":
            heartbeats[msg.get_srcSystem()] = heartbeats.get(msg.get_srcSystem(), 0) + 1
            stamps.append(msg._timestamp)
    log.close()
    assert set(heartbeats) == set(range(1, VEHICLES + 1)), heartbeats
    # 1 Hz of fleet time over 60 s (the recorder may miss the first second or two).
    assert min(heartbeats.values()) >= 0.8 * DURATION_S, heartbeats
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time()) < 3600


def test_commands_work_while_up_runs_and_sigterm_ends_it_cleanly(tmp_path: Path) -> None:
    directory = tmp_path / "run"
    ports = _port_args()
    command_port = ports[ports.index("--command-port") + 1]
    zenoh_port = ports[ports.index("--zenoh-port") + 1]
    up = _start_up(directory, "--lockstep", "--no-figures", ports=ports)
    try:
        record = directory / "companion-1.jsonl"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and up.popen.poll() is None:
            up.children = sorted(set(up.children) | set(_children(up.popen.pid)))
            if record.exists() and record.stat().st_size > 200_000:  # some seconds of steps
                break
            time.sleep(0.1)
        assert up.popen.poll() is None, up.popen.communicate(timeout=5)
        assert len(up.children) >= VEHICLES + 2, up.children
        # Commands work while `up` runs — MAVLink to the simulator's command port,
        # `track` to the companions' queryable, and a monitor snapshot of the same fleet.
        mav = ["--mavlink", f"udpout:127.0.0.1:{command_port}"]
        guided = _gcs("mode", "GUIDED", "--sysid", "2", *mav, "--timeout", "15")
        assert guided.returncode == 0, guided.stdout + guided.stderr
        zen = ["--zenoh-connect", f"tcp/127.0.0.1:{zenoh_port}", "--timeout", "15"]
        for action in ("stop", "start"):
            track = _gcs("track", action, "--sysid", "3", *zen)
            assert track.returncode == 0, track.stdout + track.stderr
        snap = _gcs("monitor", "--once", "--json", *mav, "--no-zenoh")
        assert snap.returncode == 0, snap.stderr
        seen = json.loads(snap.stdout.strip().splitlines()[-1])
        assert {v["sysid"] for v in seen["vehicles"]} == set(range(1, VEHICLES + 1)), seen
        up.popen.send_signal(signal.SIGTERM)
        code, out, err = up.wait(60)
        assert code == 0, err
        assert "Traceback" not in err
        assert not [p for p in up.children if _alive(p)], "processes outlived `up`"
        assert (directory / "metrics.json").is_file()
        assert "run folder:" in out
    finally:
        up.terminate()


@pytest.mark.parametrize("kind", ["zenoh", "companion"])
def test_a_port_in_use_is_one_line_and_nonzero(tmp_path: Path, kind: str) -> None:
    args = _port_args()
    if kind == "zenoh":
        holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        option = "--zenoh-port"
    else:
        holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        holder.bind(("127.0.0.1", 0))
        option = "--companion-port"
    port = holder.getsockname()[1]
    args[args.index(option) + 1] = str(port)
    try:
        started = time.monotonic()
        result = subprocess.run(
            [sys.executable, "-m", "gcs", "up", "--no-monitor", "--duration", "5",
             "--record", str(tmp_path / "run"), *args],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        elapsed = time.monotonic() - started
    finally:
        holder.close()
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert str(port) in lines[0] and "in use" in lines[0] and option in lines[0]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists(), "nothing may start when a port is taken"
    assert elapsed < 20
