"""Real-autopilot stacks under ``hullwatch-gcs up --autopilot arducopter|px4``: how fast they run.

For each speedup S, ``up --autopilot X --vehicles N --no-monitor --no-figures --duration
SECONDS --speedup S`` runs as a subprocess (its own run folder). While it runs, the CPU of every
process it started (the autopilots, the targets-only simulator, each companion, the recorder and
``up`` itself, found as its descendants in /proc) is sampled once a wall second (utime + stime).
After the run, its folder gives, over the tracking window (from the step at which every
companion streams to the last step all of them recorded):

- the real-time factor reached: the autopilots' simulated clock rate (S × the median
  ``clock.autopilot_rate`` of the companions' status, i.e. autopilot boot seconds per wall
  second), and the companions' fleet seconds per wall second (``k`` of the status against its
  reception time);
- CPU % of one core per process kind (median over the samples of the window);
- per companion: non-hold setpoints per wall second, latency (input read → setpoint sent, wall)
  median and p99, steps missed (``k`` gaps in its records), steps fused with every neighbour;
- MAVLink loss per sysid in ``mavlink.tlog`` (sequence-number gaps of the autopilot component);
- the position RMSE from ``metrics.json``.

"Highest speedup sustained": the largest S whose run ended normally, whose slowest autopilot ran
at ≥ 0.98 × S and whose companions each missed < 1 % of the window's steps.

The autopilots bind ports on every interface (PX4 may broadcast) and PX4 keeps lock files in
/tmp, so the benchmark runs only in a private network namespace: when ``/proc/net/dev`` lists
more than ``lo``, it re-executes itself under ``unshare --net --mount`` with loopback up and a
private tmpfs on /tmp (root only). Run folders go to ``--runs DIR`` (default: a temporary folder,
removed at the end).

    python benchmarks/bench_stack.py --autopilot arducopter|px4 [--vehicles 3]
        [--speedups 1 2 4] [--seconds 60] [--out FILE.json] [--runs DIR]
        [--autopilot-binary PATH] [--autopilot-defaults FILE]

The build: ``--autopilot-binary`` (and ``--autopilot-defaults``), else ``$HULLWATCH_ARDUCOPTER``
/ ``$HULLWATCH_PX4``, else the development copies the autopilot tests use.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib
import itertools
import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

from gcs.autopilots import AutopilotBuild, AutopilotError, resolve_autopilot  # noqa: E402

PROG = "bench_stack"
SUSTAINED_RATE = 0.98  # autopilot clock rate / speedup
SUSTAINED_MISSED = 0.01  # fraction of the window's steps a companion may miss
SAMPLE_S = 1.0
_BOOT_ALLOWANCE_S = 300.0 + 120.0  # up's engagement wait, plus start and report
_STOP_WAIT_S = 40.0
_AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1
_REEXEC_MARK = "HULLWATCH_BENCH_STACK_NETNS"
_CLK_TCK = os.sysconf("SC_CLK_TCK")


# ---------------------------------------------------------------------------------------------
# The private network namespace


def private_network() -> bool:
    """Whether this process's network namespace has loopback only (``/proc/net/dev``)."""
    try:
        rows = Path("/proc/net/dev").read_text().splitlines()[2:]
    except OSError:
        return False
    return sorted(r.split(":", 1)[0].strip() for r in rows if ":" in r) == ["lo"]


def reexec_in_namespace(argv: Sequence[str]) -> int:
    """Run this script again inside ``unshare --net --mount`` (loopback up, tmpfs /tmp)."""
    if os.geteuid() != 0:
        print(f"{PROG}: needs a private network namespace; run as root (it re-executes itself "
              "under unshare --net --mount) or inside one", file=sys.stderr)  # fmt: skip
        return 2
    unshare = shutil.which("unshare")
    if unshare is None:
        print(f"{PROG}: needs unshare (util-linux) for a private network namespace",
              file=sys.stderr)  # fmt: skip
        return 2
    script = 'ip link set lo up && mount -t tmpfs tmpfs /tmp && exec "$@"'
    command = [unshare, "--net", "--mount", "bash", "-c", script, "bash",
               sys.executable, str(Path(__file__).resolve()), *argv]  # fmt: skip
    print(f"{PROG}: not in a private network namespace: re-running inside unshare --net "
          "--mount (loopback up, private tmpfs /tmp)", file=sys.stderr, flush=True)  # fmt: skip
    env = dict(os.environ, **{_REEXEC_MARK: "1"})
    child = subprocess.Popen(command, env=env)

    def forward(sig: int, _frame: object) -> None:
        child.send_signal(sig)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, forward)
    return child.wait()


def _interrupt(sig: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(sig).name)


# ---------------------------------------------------------------------------------------------
# CPU sampling from /proc


def _stat(pid: int) -> tuple[int, float, int] | None:
    """(ppid, utime + stime [s], start time [ticks]) of ``pid``, or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / _CLK_TCK, int(fields[19])


def _machine_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of every CPU since boot (/proc/stat)."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + (values[4] if len(values) > 4 else 0)  # idle + iowait
    return sum(values) - idle, sum(values)


def descendants(root: int) -> list[int]:
    """``root`` and every process below it (ppid chains read from /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        st = _stat(int(entry.name))
        if st is not None:
            children.setdefault(st[0], []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, ()))
    return out


def classify(argv: Sequence[str], exe: str, binary: Path) -> tuple[str, str]:
    """(kind, label) of a process of the stack from its command line."""
    if "-m" in argv[:-1]:
        i = argv.index("-m")
        module = argv[i + 1]
        rest = list(argv[i + 2 :])
        if module == "estimator":
            sysid = rest[rest.index("--sysid") + 1] if "--sysid" in rest[:-1] else "?"
            return "companion", f"companion-{sysid}"
        if module == "vehicle_sim":
            return "sim", "sim"
        if module == "gcs" and rest:
            kinds = {"up": "launcher", "record": "recorder", "monitor": "monitor"}
            return kinds.get(rest[0], "other"), rest[0]
    if argv and (exe == str(binary) or Path(argv[0]).name == binary.name):
        args = list(argv[1:])
        if "--sysid" in args[:-1]:
            return "autopilot", f"autopilot-{args[args.index('--sysid') + 1]}"
        if "-i" in args[:-1]:
            return "autopilot", f"autopilot-{int(args[args.index('-i') + 1]) + 1}"
        return "autopilot", "autopilot-?"
    return "other", Path(argv[0]).name if argv else "?"


@dataclass
class Sample:
    unix_s: float
    mono_s: float
    cpu_s: dict[tuple[str, int], float]  # (label, pid) → utime + stime
    machine: tuple[int, int]


@dataclass
class CpuSampler:
    """Samples the CPU time of ``root`` and its descendants every ``period_s`` (a thread)."""

    root: int
    binary: Path
    period_s: float = SAMPLE_S
    samples: list[Sample] = field(default_factory=list)
    kinds: dict[str, str] = field(default_factory=dict)  # label → kind
    _names: dict[tuple[int, int], str] = field(default_factory=dict)  # (pid, start) → label
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _label(self, pid: int, start: int) -> str | None:
        key = (pid, start)
        if key not in self._names:
            try:
                raw = Path(f"/proc/{pid}/cmdline").read_bytes()
                exe = os.readlink(f"/proc/{pid}/exe")
            except OSError:
                return None
            argv = [a.decode(errors="replace") for a in raw.split(b"\0") if a]
            kind, label = classify(argv, exe, self.binary)
            if kind == "other":
                label = f"{label}-{pid}"
            self._names[key] = label
            self.kinds[label] = kind
        return self._names[key]

    def sample(self) -> None:
        cpu: dict[tuple[str, int], float] = {}
        for pid in descendants(self.root):
            st = _stat(pid)
            if st is None:
                continue
            label = self._label(pid, st[2])
            if label is not None:
                cpu[(label, pid)] = st[1]
        self.samples.append(Sample(time.time(), time.monotonic(), cpu, _machine_ticks()))

    def _run(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(OSError, ValueError, IndexError):
                self.sample()
            self._stop.wait(self.period_s)


def wait_quiet(max_busy: float, timeout_s: float, window_s: float = 5.0) -> dict[str, Any]:
    """Wait until the whole machine was busy at most ``max_busy`` % of one core over the last
    ``window_s`` (other work sharing the cores skews every figure), at most ``timeout_s``."""
    started = time.monotonic()
    ticks = [(time.monotonic(), _machine_ticks())]
    busy = None
    while True:
        time.sleep(1.0)
        ticks.append((time.monotonic(), _machine_ticks()))
        ticks = [t for t in ticks if t[0] >= ticks[-1][0] - window_s - 0.5]
        (_, (b0, t0)), (_, (b1, t1)) = ticks[0], ticks[-1]
        if t1 > t0 and ticks[-1][0] - ticks[0][0] >= window_s:
            busy = 100.0 * (os.cpu_count() or 1) * (b1 - b0) / (t1 - t0)
            if busy <= max_busy:
                return {"quiet": True, "busy_before": busy, "waited_s": time.monotonic() - started}
        if time.monotonic() - started >= timeout_s:
            return {"quiet": False, "busy_before": busy, "waited_s": time.monotonic() - started}


def cpu_figures(
    samples: Sequence[Sample], kinds: dict[str, str], window: tuple[float, float] | None
) -> dict[str, Any]:
    """CPU % of one core over the sampling intervals inside ``window`` (Unix s): per process,
    per kind (the kind's total and its mean per process), the whole machine; medians."""
    per_label: dict[str, list[float]] = {}
    per_kind_total: dict[str, list[float]] = {}
    per_kind_each: dict[str, list[float]] = {}
    machine: list[float] = []
    stack: list[float] = []
    other: list[float] = []
    for a, b in itertools.pairwise(samples):
        if window is not None and not (window[0] <= a.unix_s and b.unix_s <= window[1]):
            continue
        wall = b.mono_s - a.mono_s
        if wall <= 0:
            continue
        totals: dict[str, list[float]] = {}
        for key, cpu in b.cpu_s.items():
            if key not in a.cpu_s:
                continue
            pct = 100.0 * (cpu - a.cpu_s[key]) / wall
            per_label.setdefault(key[0], []).append(pct)
            totals.setdefault(kinds.get(key[0], "other"), []).append(pct)
        for kind, values in totals.items():
            per_kind_total.setdefault(kind, []).append(sum(values))
            per_kind_each.setdefault(kind, []).append(sum(values) / len(values))
        busy = b.machine[0] - a.machine[0]
        total = b.machine[1] - a.machine[1]
        ours = sum(sum(v) for v in totals.values())
        stack.append(ours)
        if total > 0:
            machine.append(100.0 * (os.cpu_count() or 1) * busy / total)
            other.append(max(0.0, machine[-1] - ours))
    med = _median
    return {
        "intervals": len(stack),
        "per_process": {k: med(v) for k, v in sorted(per_label.items())},
        "per_kind_total": {k: med(v) for k, v in sorted(per_kind_total.items())},
        "per_kind_each": {k: med(v) for k, v in sorted(per_kind_each.items())},
        "processes_per_kind": {
            k: len({lbl for lbl, kd in kinds.items() if kd == k and lbl in per_label})
            for k in sorted(per_kind_total)
        },
        "stack_total": med(stack),
        "machine_all_cores": med(machine),
        "machine_other_load": med(other),
        "machine_cores": os.cpu_count(),
    }


# ---------------------------------------------------------------------------------------------
# Reading the run folder


def _median(values: Iterable[float]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


def tlog_loss(path: Path, component: int = _AUTOPILOT_COMPONENT) -> dict[str, Any]:
    """Frames lost per sysid from the sequence numbers of ``component``'s frames in a tlog
    (8-byte time stamp + raw MAVLink 1 / 2 frame each), parsed directly so that messages the
    dialect does not know still count. A link has one sequence per sender, so only the
    autopilot's own component is judged (forwarded frames of other components skip numbers).
    Sequence numbers are unwrapped (each to the value nearest the previous one): lost = the
    numbers in the span never received; a repeated number is a duplicate, a late one no loss."""
    data = path.read_bytes() if path.is_file() else b""
    last: dict[int, int] = {}
    seen: dict[int, set[int]] = {}
    received: dict[int, int] = {}
    other = unparsed = 0
    i = 0
    while i + 8 < len(data):
        j = i + 8
        magic = data[j]
        if magic == 0xFE and j + 6 <= len(data):
            length, seq, sysid, comp = data[j + 1], data[j + 2], data[j + 3], data[j + 4]
            size = 6 + length + 2
        elif magic == 0xFD and j + 10 <= len(data):
            length, flags = data[j + 1], data[j + 2]
            seq, sysid, comp = data[j + 4], data[j + 5], data[j + 6]
            size = 10 + length + 2 + (13 if flags & 0x01 else 0)
        else:
            unparsed += 1
            i += 1
            continue
        i = j + size
        if comp != component:
            other += 1
            continue
        previous = last.get(sysid)
        u = seq if previous is None else previous + (seq - previous + 128) % 256 - 128
        last[sysid] = u
        seen.setdefault(sysid, set()).add(u)
        received[sysid] = received.get(sysid, 0) + 1
    per = {}
    for sysid in sorted(received):
        numbers = seen[sysid]
        span = max(numbers) - min(numbers) + 1
        gone = span - len(numbers)
        per[str(sysid)] = {
            "received": received[sysid],
            "lost": gone,
            "duplicates": received[sysid] - len(numbers),
            "loss": gone / span,
        }
    return {
        "component": component,
        "per_sysid": per,
        "other_frames": other,
        "unparsed_bytes": unparsed,
    }


def _fit_wall(rows: Sequence[dict[str, Any]]) -> tuple[float, float] | None:
    """Unix time of status reception = a + b · k (least squares); (a, b) or None."""
    pts = [
        (r["k"], r["received_unix_s"])
        for r in rows
        if isinstance(r.get("k"), int) and isinstance(r.get("received_unix_s"), float)
    ]
    if len(pts) < 3 or len({k for k, _ in pts}) < 2:
        return None
    ks = np.array([p[0] for p in pts], dtype=float)
    ts = np.array([p[1] for p in pts], dtype=float)
    b, a = np.polyfit(ks, ts, 1)
    return float(a), float(b)


def analyse_run(directory: Path, speedup: float) -> dict[str, Any]:
    """The figures of one ``up`` run folder over its tracking window."""
    manifest = json.loads((directory / "run.json").read_text())
    metrics_path = directory / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
    dt = 0.1
    if metrics is not None:
        dt = float(metrics.get("parameters", {}).get("dt_s", dt))
    n = int(manifest["trackers"])
    sysids = list(range(1, n + 1))
    records = {s: read_jsonl(directory / f"companion-{s}.jsonl") for s in sysids}
    status = read_jsonl(directory / "status.jsonl")
    streaming = {
        s: [r["k"] for r in rows if r.get("engagement") == "streaming"]
        for s, rows in records.items()
    }
    if not all(streaming.values()):
        return {"window": None, "error": "not every companion streamed"}
    engaged = manifest.get("engaged_at_t_s")
    k0 = round(engaged / dt) if engaged is not None else max(v[0] for v in streaming.values())
    k1 = min(v[-1] for v in streaming.values())
    expected = k1 - k0 + 1
    in_window = [r for r in status if isinstance(r.get("k"), int) and k0 <= r["k"] <= k1]
    fit_all = _fit_wall(in_window)
    companions: dict[str, Any] = {}
    ap_rates: list[float] = []
    ap_each: dict[str, float | None] = {}
    fleet_rates: list[float] = []
    for s in sysids:
        rows = [r for r in records[s] if k0 <= r["k"] <= k1]
        ks = {r["k"] for r in rows}
        stream_rows = [r for r in rows if r.get("engagement") == "streaming"]
        fused_all = sum(len(r.get("fused", [])) >= 1 + len(r.get("neighbours", [])) for r in rows)
        setpoints = sum(
            1 for r in stream_rows if r.get("setpoint") and not r["setpoint"].get("hold", False)
        )
        latency = [1e3 * r["latency_s"] for r in stream_rows if r.get("latency_s") is not None]
        processing = [
            1e3 * r["processing_s"] for r in stream_rows if r.get("processing_s") is not None
        ]
        mine = [r for r in in_window if r.get("sysid") == s]
        ours = [r for r in status if r.get("sysid") == s and isinstance(r.get("body"), dict)]
        last = ours[-1]["body"] if ours else {}
        fit = _fit_wall(mine) or fit_all
        wall_per_step = fit[1] if fit is not None else dt / speedup
        fleet_rate = dt / wall_per_step
        fleet_rates.append(fleet_rate)
        rates = [
            c["autopilot_rate"]
            for r in mine
            if isinstance(c := r.get("body", {}).get("clock"), dict)
            and isinstance(c.get("autopilot_rate"), float)
        ]
        lags = [
            abs(c["autopilot_lag_s"])
            for r in mine
            if isinstance(c := r.get("body", {}).get("clock"), dict)
            and isinstance(c.get("autopilot_lag_s"), float)
        ]
        ap_rates += rates
        med_rate = _median(rates)
        ap_each[str(s)] = None if med_rate is None else speedup * med_rate
        companions[str(s)] = {
            "steps_expected": expected,
            "steps_recorded": len(ks),
            "steps_missed": expected - len(ks),
            "missed_fraction": (expected - len(ks)) / expected,
            "steps_not_streaming": len(rows) - len(stream_rows),
            "steps_fused_with_every_neighbour": fused_all,
            "fused_every_fraction": fused_all / max(1, len(rows)),
            "setpoints": setpoints,
            "setpoints_per_wall_s": setpoints / (expected * wall_per_step),
            "latency_p50_ms": _median(latency),
            "latency_p99_ms": _percentile(latency, 99),
            "latency_max_ms": max(latency) if latency else None,
            "processing_p50_ms": _median(processing),
            "fleet_s_per_wall_s": fleet_rate,
            "autopilot_real_time_factor": ap_each[str(s)],
            "autopilot_lag_p50_s": _median(lags),
            "autopilot_lag_max_s": max(lags) if lags else None,
            "last_engagement": last.get("engagement"),
            "last_reason": last.get("reason"),
        }
    med_ap = _median(ap_rates)
    wall_s = manifest.get("wall_s")
    rmse = None
    if metrics is not None and metrics.get("runs"):
        run = metrics["runs"][0]
        rmse = {
            "t0_200": run.get("position_rmse_m", {}).get("t0_200"),
            "t50_200": run.get("position_rmse_m", {}).get("t50_200"),
            "final": run.get("final_position_rmse_m"),
            "min_separation_m": run.get("min_separation_m"),
        }
    window_unix = None
    if fit_all is not None:
        window_unix = (fit_all[0] + fit_all[1] * k0, fit_all[0] + fit_all[1] * k1)
    return {
        "window": {
            "k0": k0,
            "k1": k1,
            "steps": expected,
            "fleet_s": expected * dt,
            "unix_s": window_unix,
        },
        "real_time_factor": {
            "autopilots": None if med_ap is None else speedup * med_ap,
            "autopilots_median_rate": med_ap,
            "autopilots_each": ap_each,
            "autopilots_slowest": min((v for v in ap_each.values() if v is not None), default=None),
            "companions_fleet_s_per_wall_s": _median(fleet_rates),
            "up_duration_per_wall_s": (
                float(manifest["duration_s"]) / wall_s
                if wall_s and manifest.get("duration_s")
                else None
            ),
        },
        "engaged_at_t_s": engaged,
        "tracking_wall_s": wall_s,
        "companions": companions,
        "mavlink": tlog_loss(directory / "mavlink.tlog"),
        "rmse_m": rmse,
    }


# ---------------------------------------------------------------------------------------------
# Running one speedup


def resolve_build(args: argparse.Namespace) -> AutopilotBuild | str:
    if args.autopilot_binary is not None:
        try:
            return resolve_autopilot(args.autopilot, args.autopilot_binary,
                                     args.autopilot_defaults)  # fmt: skip
        except AutopilotError as exc:
            return str(exc)
    kit = importlib.import_module("autopilot_kit")  # tests/: the development builds
    found = kit.arducopter_build() if args.autopilot == "arducopter" else kit.px4_build()
    return found if isinstance(found, AutopilotBuild | str) else f"no {args.autopilot} build"


def run_one(
    build: AutopilotBuild,
    vehicles: int,
    speedup: float,
    seconds: float,
    runs: Path,
    quiet: tuple[float, float],
    attempt: int = 1,
) -> dict[str, Any]:
    before = wait_quiet(*quiet) if quiet[1] > 0 else {"quiet": None}
    if before["quiet"] is False:
        print(f"{PROG}: the machine stayed busy ({before['busy_before']:.0f} % of a core) for "
              f"{quiet[1]:g} s: measuring anyway", file=sys.stderr)  # fmt: skip
    name = f"{build.stack}-x{speedup:g}" + (f"-{attempt}" if attempt > 1 else "")
    directory = runs / name
    if directory.exists():
        shutil.rmtree(directory)
    log = runs / f"{name}.log"
    argv = [sys.executable, "-m", "gcs", "up", "--autopilot", build.stack,
            "--autopilot-binary", str(build.binary), "--vehicles", str(vehicles),
            "--no-monitor", "--no-figures", "--duration", repr(seconds),
            "--speedup", repr(speedup), "--record", str(directory)]  # fmt: skip
    if build.defaults is not None:
        argv += ["--autopilot-defaults", str(build.defaults)]
    print(f"{PROG}: speedup {speedup:g}: {shlex.join(argv[1:])}", file=sys.stderr, flush=True)
    timeout = _BOOT_ALLOWANCE_S + seconds / speedup
    started = time.monotonic()
    with log.open("wb") as out:
        popen = subprocess.Popen(argv, cwd=REPO, stdin=subprocess.DEVNULL, stdout=out,
                                 stderr=subprocess.STDOUT)  # fmt: skip
        sampler = CpuSampler(popen.pid, build.binary)
        sampler.start()
        timed_out = False
        try:
            popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        except KeyboardInterrupt:
            popen.send_signal(signal.SIGTERM)
            popen.wait(timeout=_STOP_WAIT_S)
            raise
        finally:
            if popen.poll() is None:
                popen.send_signal(signal.SIGTERM)
                try:
                    popen.wait(timeout=_STOP_WAIT_S)
                except subprocess.TimeoutExpired:
                    popen.kill()
                    popen.wait()
            sampler.stop()
    wall = time.monotonic() - started
    tail = [x for x in log.read_text(errors="replace").splitlines() if x.strip()][-3:]
    result: dict[str, Any] = {
        "speedup": speedup,
        "attempt": attempt,
        "exit_code": popen.returncode,
        "timed_out": timed_out,
        "wall_s": wall,
        "run": directory.name,
        "log_tail": tail,
        "machine_before": before,
    }
    try:
        result.update(analyse_run(directory, speedup))
    except (OSError, ValueError, KeyError) as exc:
        result["error"] = f"cannot read the run folder: {exc}"
        result["window"] = None
    window = result["window"]["unix_s"] if result.get("window") else None
    cpu = cpu_figures(sampler.samples, sampler.kinds, window) if window else None
    if cpu is None or cpu["intervals"] < 3:  # no window, or too short: the whole run
        cpu = cpu_figures(sampler.samples, sampler.kinds, None)
        cpu["over"] = "the whole run"
    else:
        cpu["over"] = "the tracking window"
    result["cpu_percent_of_one_core"] = cpu
    result["sustained"] = sustained(result)
    return result


def other_load(result: dict[str, Any]) -> float | None:
    """CPU of processes outside the stack during the run's window [% of one core]."""
    value = result.get("cpu_percent_of_one_core", {}).get("machine_other_load")
    return None if value is None else float(value)


def attempt_summary(r: dict[str, Any]) -> dict[str, Any]:
    companions = r.get("companions") or {}
    rtf = r.get("real_time_factor") or {}
    return {
        "attempt": r["attempt"],
        "exit_code": r["exit_code"],
        "machine_other_load": other_load(r),
        "autopilots_slowest": rtf.get("autopilots_slowest"),
        "missed_fraction_max": max(
            (c["missed_fraction"] for c in companions.values()), default=None
        ),
        "sustained": r["sustained"],
    }


def sustained(result: dict[str, Any]) -> bool:
    if result.get("exit_code") != 0 or result.get("window") is None:
        return False
    slowest = result["real_time_factor"]["autopilots_slowest"]
    missed = max(c["missed_fraction"] for c in result["companions"].values())
    return bool(
        slowest is not None
        and slowest >= SUSTAINED_RATE * result["speedup"]
        and missed < SUSTAINED_MISSED
    )


# ---------------------------------------------------------------------------------------------
# Output


def _f(value: float | None, fmt: str = ".1f") -> str:
    return "—" if value is None else format(value, fmt)


def print_run(stack: str, r: dict[str, Any]) -> None:
    before = r.get("machine_before", {}).get("busy_before")
    print(f"\n{stack}, speedup {r['speedup']:g}: exit {r['exit_code']}"
          f"{' (timed out)' if r['timed_out'] else ''}, {r['wall_s']:.0f} s wall; machine "
          f"busy {_f(before)} % of a core before the run")  # fmt: skip
    if r.get("window") is None:
        print(f"  no tracking window: {r.get('error', '?')}; {' | '.join(r['log_tail'])}")
        return
    w, rtf = r["window"], r["real_time_factor"]
    print(f"  window: steps {w['k0']}–{w['k1']} ({w['fleet_s']:.1f} fleet s), engaged at "
          f"t = {_f(r['engaged_at_t_s'])} s")  # fmt: skip
    each = ", ".join(f"{s}: {_f(v, '.2f')}" for s, v in rtf["autopilots_each"].items())
    print(
        f"  real-time factor: autopilots {_f(rtf['autopilots'], '.2f')}x ({each}); "
        f"companions {_f(rtf['companions_fleet_s_per_wall_s'], '.2f')} fleet s / wall s"
    )
    cpu = r["cpu_percent_of_one_core"]
    kinds = ", ".join(
        f"{k} {_f(cpu['per_kind_each'][k])}" + (f" each × {n}" if n > 1 else "")
        for k, n in cpu["processes_per_kind"].items()
    )
    print(
        f"  CPU % of a core (median of {cpu['intervals']} s): {kinds}; stack "
        f"{_f(cpu['stack_total'])}, machine {_f(cpu['machine_all_cores'])} of "
        f"{100 * (cpu['machine_cores'] or 1)} (other load {_f(cpu['machine_other_load'])})"
    )
    print("  sysid  setpoints/s  latency p50 / p99 ms  missed steps  fused with all  tlog loss"
          "       at the end")  # fmt: skip
    loss = r["mavlink"]["per_sysid"]
    for s, c in r["companions"].items():
        lost = loss.get(s)
        lost_text = "—" if lost is None else f"{100 * lost['loss']:.2f} % of {lost['received']}"
        print(f"  {s:>5}  {c['setpoints_per_wall_s']:11.2f}  "
              f"{_f(c['latency_p50_ms'], '8.1f')} / {_f(c['latency_p99_ms'], '6.1f')}    "
              f"{c['steps_missed']:5d} / {c['steps_expected']:<5d} "
              f"{100 * c['fused_every_fraction']:9.1f} %   {lost_text:<18} "
              f"{c['last_engagement']}")  # fmt: skip
    rm = r["rmse_m"] or {}
    print(f"  RMSE t0–200 {_f(rm.get('t0_200'), '.2f')} m, t50–200 {_f(rm.get('t50_200'), '.2f')}"
          f" m, final {_f(rm.get('final'), '.2f')} m; sustained: {r['sustained']}")  # fmt: skip


def build_summary(build: AutopilotBuild) -> dict[str, Any]:
    """The build by file name and SHA-256 (where it lives on this machine is no result)."""
    files = {"binary": build.binary, "defaults": build.defaults}
    out: dict[str, Any] = {"stack": build.stack}
    for key, path in files.items():
        if path is None:
            out[key] = None
            continue
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
        out[key] = {"name": path.name, "sha256": digest}
    return out


def redact(value: Any, build: AutopilotBuild, runs: Path) -> Any:
    """``value`` with the build's folders and the runs folder (paths of this machine) replaced
    by ``<build>`` and ``<runs>`` in every string."""
    names = {str(p.parent): "<build>" for p in (build.binary, build.defaults) if p is not None}
    names[str(runs)] = "<runs>"
    if isinstance(value, str):
        for folder in sorted(names, key=len, reverse=True):
            value = value.replace(folder, names[folder])
        return value
    if isinstance(value, dict):
        return {k: redact(v, build, runs) for k, v in value.items()}
    if isinstance(value, list):
        return [redact(v, build, runs) for v in value]
    return value


def main(argv: Sequence[str] | None = None) -> int:
    raw = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--autopilot", choices=("arducopter", "px4"), required=True)
    parser.add_argument("--vehicles", type=int, default=3)
    parser.add_argument("--speedups", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    parser.add_argument("--seconds", type=float, default=60.0, help="fleet s of tracking a run")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE.json")
    parser.add_argument("--runs", type=Path, default=None, metavar="DIR",
                        help="keep the run folders here (default: a temporary folder)")  # fmt: skip
    parser.add_argument("--quiet-load", type=float, default=30.0, metavar="PCT",
                        help="before each run, wait until the machine is busy at most PCT %% "
                        "of one core over 5 s (default 30)")  # fmt: skip
    parser.add_argument("--quiet-wait", type=float, default=180.0, metavar="S",
                        help="wait at most S s for that (default 180; 0: do not wait)")  # fmt: skip
    parser.add_argument("--attempts", type=int, default=3, metavar="K",
                        help="run a speedup again, up to K runs, while other work used more "
                        "than --max-other-load during it; the least disturbed run is kept "
                        "(default 3)")  # fmt: skip
    parser.add_argument("--max-other-load", type=float, default=40.0, metavar="PCT",
                        help="%% of one core (default 40)")  # fmt: skip
    parser.add_argument("--autopilot-binary", default=None, metavar="PATH")
    parser.add_argument("--autopilot-defaults", default=None, metavar="FILE")
    args = parser.parse_args(raw)
    if not private_network():
        if os.environ.get(_REEXEC_MARK):
            print(f"{PROG}: unshare gave no private network namespace", file=sys.stderr)
            return 2
        return reexec_in_namespace(raw)
    build = resolve_build(args)
    if isinstance(build, str):
        print(f"{PROG}: {build}", file=sys.stderr)
        return 2
    keep = args.runs is not None
    runs = args.runs.absolute() if keep else Path(tempfile.mkdtemp(prefix="bench-stack-"))
    runs.mkdir(parents=True, exist_ok=True)
    results = []
    signal.signal(signal.SIGINT, signal.default_int_handler)  # ignored in a background job
    signal.signal(signal.SIGTERM, _interrupt)
    quiet = (float(args.quiet_load), float(args.quiet_wait))
    try:
        for speedup in args.speedups:
            tries: list[dict[str, Any]] = []
            for attempt in range(1, max(1, args.attempts) + 1):
                r = run_one(build, args.vehicles, float(speedup), float(args.seconds), runs,
                            quiet, attempt)  # fmt: skip
                print_run(build.stack, r)
                tries.append(r)
                load = other_load(r)
                if (load is not None and load <= args.max_other_load) or attempt == args.attempts:
                    break
                limit = f"limit {args.max_other_load:g}"
                print(f"{PROG}: other work used {_f(load, '.0f')} % of a core during the run "
                      f"({limit}): running it again", file=sys.stderr)  # fmt: skip
            best = min(tries, key=lambda t: (other_load(t) is None, other_load(t) or 0.0))
            best["disturbed"] = (other_load(best) or 0.0) > args.max_other_load
            best["attempts"] = [attempt_summary(t) for t in tries]
            results.append(best)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    finally:
        if not keep:
            shutil.rmtree(runs, ignore_errors=True)
    print(f"\n{build.stack}: speedup  autopilots  worst missed  other load  runs  sustained")
    for r in results:
        a = attempt_summary(r)
        missed = a["missed_fraction_max"]
        print(f"{build.stack}: {r['speedup']:7g}  {_f(a['autopilots_slowest'], '9.2f')}x  "
              f"{_f(None if missed is None else 100 * missed, '10.1f')} %  "
              f"{_f(a['machine_other_load'], '8.0f')} %  {len(r['attempts']):4d}  "
              f"{r['sustained']}{' (disturbed)' if r['disturbed'] else ''}")  # fmt: skip
    ok = [r["speedup"] for r in results if r["sustained"]]
    highest = max(ok) if ok else None
    print(f"\n{build.stack}: highest speedup sustained: {_f(highest, 'g')} (slowest autopilot ≥ "
          f"{SUSTAINED_RATE:g} × speedup, every companion missed < {100 * SUSTAINED_MISSED:g} % "
          "of steps)")  # fmt: skip
    document = {
        "benchmark": "bench_stack",
        "autopilot": build.stack,
        "build": build_summary(build),
        "vehicles": args.vehicles,
        "seconds": args.seconds,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "disturbance": {
            "quiet_load_pct": args.quiet_load,
            "quiet_wait_s": args.quiet_wait,
            "attempts": args.attempts,
            "max_other_load_pct": args.max_other_load,
        },
        "criteria": {
            "autopilot_rate_over_speedup_min": SUSTAINED_RATE,
            "companion_missed_fraction_max": SUSTAINED_MISSED,
        },
        "highest_speedup_sustained": highest,
        "runs": results,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(redact(document, build, runs), indent=2) + "\n")
        print(f"{PROG}: wrote {args.out}")
    return 0 if results and all(r["exit_code"] == 0 for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
