"""``sweep --scheduler``: a real ``dask scheduler`` and two ``dask worker`` processes on loopback.

The sweep table from the cluster must equal the local run's bit for bit, also when a worker is
killed (SIGKILL) in the middle of the sweep and Dask redoes the units it held.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

distributed = pytest.importorskip(
    "distributed", reason="Dask distributed is not installed (pip install 'hullwatch[cluster]')"
)

from gcs.sweep import SweepSpec, parse_sweep, run_sweep, write_table  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

REPO = Path(__file__).resolve().parents[2]
START_TIMEOUT_S = 60.0

# 2 grid points × 4 seeds in chunks of 1 = 8 units; 52 s of fleet time (the metric window
# starts at 50 s) at dt 0.2 s keeps each unit well under a second of CPU.
SWEEP: dict[str, Any] = {
    "sweep": {"seeds": 4, "chunk_seeds": 1},
    "scenario": {"case": "spread", "duration_s": 52.0, "dt_s": 0.2},
    "axes": {"sensor.sigma_m": [5.0, 20.0]},
}


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def _start(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "dask", *args],
            env=_env(),
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: killpg reaches every child
        )


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@dataclass
class Cluster:
    address: str
    scheduler: subprocess.Popen[bytes]
    workers: list[subprocess.Popen[bytes]]

    def worker_count(self) -> int:
        with distributed.Client(self.address, timeout="10s") as client:
            return len(client.scheduler_info()["workers"])


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    port = _free_tcp_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        scheduler = _start(
            ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            tmp_path / "scheduler.log",
        )
        procs.append(scheduler)
        workers = []
        for i in range(2):
            w = _start(
                [
                    "worker",
                    address,
                    "--host",
                    "127.0.0.1",
                    "--nworkers",
                    "1",
                    "--nthreads",
                    "1",
                    "--no-dashboard",
                    "--death-timeout",
                    "60",
                    "--name",
                    f"hullwatch-test-{i}",
                ],
                tmp_path / f"worker{i}.log",
            )
            procs.append(w)
            workers.append(w)
        with distributed.Client(address, timeout=f"{START_TIMEOUT_S}s") as client:
            client.wait_for_workers(2, timeout=START_TIMEOUT_S)
        yield Cluster(address=address, scheduler=scheduler, workers=workers)
    finally:
        for p in reversed(procs):
            _stop(p)


@pytest.fixture(scope="module")
def local_table(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict[str, Any]], bytes]:
    spec = parse_sweep(SWEEP)
    rows, wall_s = run_sweep(spec, workers=1)
    out = tmp_path_factory.mktemp("local")
    write_table(out, spec, rows, wall_s)
    return rows, (out / "sweep.csv").read_bytes()


def _cluster_table(
    spec: SweepSpec, address: str, out: Path, progress: Any = None
) -> tuple[list[dict[str, Any]], bytes]:
    rows, wall_s = run_sweep(spec, scheduler=address, progress=progress)
    write_table(out, spec, rows, wall_s)
    return rows, (out / "sweep.csv").read_bytes()


def test_cluster_table_equals_local_bit_for_bit(
    cluster: Cluster, local_table: tuple[list[dict[str, Any]], bytes], tmp_path: Path
) -> None:
    rows, csv_bytes = _cluster_table(parse_sweep(SWEEP), cluster.address, tmp_path)
    local_rows, local_csv = local_table
    assert len(rows) == 2 and all(r["seeds"] == 4 for r in rows)
    assert rows[0]["rmse_t50_200_mean_m"] != rows[1]["rmse_t50_200_mean_m"]  # σ changes it
    assert rows == local_rows  # floats compared with ==: bit for bit
    assert csv_bytes == local_csv
    assert cluster.worker_count() == 2


def test_worker_killed_mid_sweep_still_gives_the_full_identical_table(
    cluster: Cluster, local_table: tuple[list[dict[str, Any]], bytes], tmp_path: Path
) -> None:
    victim = cluster.workers[0]
    seen: list[tuple[int, int]] = []
    held: list[str] = []  # the units the victim was processing when it was killed
    killed_at: list[int] = []  # the progress report after which it was killed
    with distributed.Client(cluster.address, timeout="10s", set_as_default=False) as watcher:
        workers = watcher.scheduler_info()["workers"]
        address = next(a for a, w in workers.items() if str(w["name"]).endswith("-0"))

        def progress(done: int, total: int) -> None:
            seen.append((done, total))
            if done >= 2 and victim.poll() is None:
                # Kill at the first report after which the victim holds a unit: on a busy
                # machine it can hold none at one report and some at the next.
                units = watcher.processing(workers=[address])[address]
                if units:
                    held.extend(str(k) for k in units)
                    killed_at.append(len(seen) - 1)
                    os.killpg(victim.pid, signal.SIGKILL)
                    victim.wait(timeout=10)

        rows, csv_bytes = _cluster_table(parse_sweep(SWEEP), cluster.address, tmp_path, progress)
        deadline = time.monotonic() + 30.0
        while len(watcher.scheduler_info()["workers"]) != 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(watcher.scheduler_info()["workers"]) == 1
    # The control: the kill came while units were outstanding and the victim held some, so
    # Dask had to run them again elsewhere for the table to be complete.
    assert victim.returncode == -signal.SIGKILL
    assert held, "the killed worker held no unit"
    kill_at = killed_at[0]
    assert seen[kill_at][0] < seen[kill_at][1]
    assert seen[-1] == (8, 8)
    assert rows == local_table[0]
    assert csv_bytes == local_table[1]


def test_scheduler_that_is_not_there_is_one_line_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from gcs import sweep as sweep_module
    from gcs.cli import main

    monkeypatch.setattr(sweep_module, "CONNECT_TIMEOUT_S", 2.0)
    sweep = tmp_path / "s.toml"
    sweep.write_text("[sweep]\nseeds = 1\n[scenario]\nduration_s = 52.0\n[axes]\ntrackers = [1]\n")
    address = f"tcp://127.0.0.1:{_free_tcp_port()}"
    out = tmp_path / "o"
    code = main(["sweep", str(sweep), "--out", str(out), "--no-progress", "--scheduler", address])
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert code == 1
    assert len(errors) == 1 and address in errors[0], errors
    assert not (out / "sweep.csv").exists()
