"""Fuzzed MAVLink datagrams on every link the project listens on.

The simulator (each vehicle's companion link and the shared GCS socket), the companion's
autopilot link (UDP and TCP), the monitor and the recorder: 100,000 datagrams each, but the
monitor and the recorder 50,000 in CI (``_GCS_DATAGRAMS``; ``HULLWATCH_FAULTS_FULL=1``: 100,000,
see ``fuzz_scale``). Each receiver keeps running, counts
exactly what pymavlink makes of the datagrams (computed here with pymavlink: see
``mavlink_fuzz``), the kernel dropped none of them, and a valid message afterwards takes effect.

Every receiver is a real process on real sockets, and parsing hostile bytes is what bounds a
run: two receivers are fuzzed at a time (two simulators; the UDP and the TCP companion; the
monitor and the recorder), one on each core, and the four stream receivers get the same
telemetry run, whose expected counts are parsed once.
"""

from __future__ import annotations

import contextlib
import json
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

import fuzz_scale as scale
import mavlink_fuzz as fz
from companion_testkit import Fleet, StatusWatcher, wait_for
from sim_testkit import REPO, Client, companion_client, free_ports, gcs_client, running_sim

pytestmark = [pytest.mark.timeout(scale.timeout_s(300, 900))]


def _sim_sources(output: str) -> dict[int, int]:
    """sysid → the simulator's companion source port, from its address lines."""
    return {
        int(m.group(1)): int(m.group(2))
        for m in re.finditer(r"vehicle sysid (\d+): companion .*?\(from [\d.]+:(\d+)\)", output)
    }


def _sim_expected(parsed: list[list[fz.Parsed] | None], sysid: int | None, n: int) -> Counter[str]:
    """The simulator's endpoint counters for datagrams parsed one by one (its parser is reset
    per datagram); ``sysid`` None: the shared GCS socket (routed by target_system)."""
    out: Counter[str] = Counter()
    for messages in parsed:
        out["datagrams"] += 1
        if messages is None:
            out["dropped_parser_error"] += 1
            continue
        for m in messages:
            if m.name == "BAD_DATA":
                if "signature" in m.reason:
                    out["dropped_bad_signature"] += 1
                elif "CRC" in m.reason:
                    out["dropped_bad_crc"] += 1
                elif "length" in m.reason:
                    out["dropped_bad_length"] += 1
                else:
                    out["dropped_garbage"] += 1
            elif m.name.startswith("UNKNOWN"):
                out["dropped_unknown_id"] += 1
            elif sysid is not None:
                t = m.target_system
                key = "received" if t is None or t in (0, sysid) else "dropped_other_sysid"
                out[key] += 1
            else:
                t = m.target_system
                key = "received" if t is None or 0 <= t <= n else "dropped_other_sysid"
                out[key] += 1
    return out


def _drain(client: Client, port: int, wall_s: float = 15.0) -> None:
    """Read what queued up at a client while it was not reading: its socket and what pymavlink
    holds parsed or unparsed (a connection reads a datagram per message it returns, so after a
    flood of replies most of them wait in its buffer when the socket is already empty)."""
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        if client.conn.recv_match(blocking=False) is not None:
            continue
        if (fz.udp_socket_state(port) or (0, 0))[0] == 0:
            break
    client.drain(0.05)


def _counts(text: str) -> dict[str, int]:
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", text)}


def _concurrently(*bodies: Callable[[], str]) -> None:
    """Run the bodies (each fuzzing its own processes) in threads; print their lines, raise the
    first failure. The receivers are separate processes: two of them use both cores."""
    with ThreadPoolExecutor(len(bodies)) as pool:
        futures = [pool.submit(body) for body in bodies]
        lines = [f.result() for f in futures]
    print("\n".join(lines))


def _fuzz_simulator(links: str) -> str:
    """One simulator (2 vehicles) fuzzed with 100,000 datagrams on one vehicle's companion link
    (``links`` = "vehicle1", "vehicle2") or on its shared GCS socket ("gcs")."""
    n_vehicles = 2
    with running_sim(vehicles=n_vehicles, speedup=2.0) as sim:
        sources = _sim_sources("".join(sim.output))
        assert sorted(sources) == [1, 2], "".join(sim.output)
        own: int | None = None  # the vehicle whose link is fuzzed (None: the GCS socket)
        if links != "gcs":
            own = int(links.removeprefix("vehicle"))
            client = companion_client(sim, own - 1)
            address, seed = ("127.0.0.1", sources[own]), 10 + own
        else:
            client = gcs_client(sim)
            address, seed = ("127.0.0.1", sim.gcs_bind), 13
        try:
            client.wait_type("HEARTBEAT", sysid=own or 1)  # control: the link answers
            datagrams = fz.pool(seed, fz.Sender(255, 190, own or 1, telemetry=False))
            order = fz.sequence(seed, datagrams)
            per = fz.parse_each(datagrams)
            expected = _sim_expected([per[j] for j in order], own, n_vehicles)
            started = time.monotonic()  # the fuzz itself: sent until its socket is drained
            drops = fz.send_paced(
                address,
                [datagrams[j] for j in order],
                alive=lambda: sim.proc.poll() is None,
                wall_s=150,
            )
            assert drops == 0, f"the kernel dropped {drops} datagrams to {address}"
            fuzz_s = time.monotonic() - started
            # A valid command on every link still works after the fuzz (the GCS socket: to
            # each vehicle). Replies to the fuzz's own hostile REQUEST_MESSAGEs (UNSUPPORTED)
            # may still be on their way while the simulator handles the last datagrams it read:
            # drained and asked again until accepted, within a deadline.
            port = sim.gcs_target if own is None else sim.companion_base + own - 1
            for sysid in (1, 2) if own is None else (own,):
                deadline = time.monotonic() + 60
                while True:
                    _drain(client, port)
                    ack = client.command(sysid, 512, 148, wall_s=15)
                    if ack.result == 0:
                        break
                    assert time.monotonic() < deadline, f"REQUEST_MESSAGE refused: {ack}"
                if own is not None:
                    client.wait_type("AUTOPILOT_VERSION", sysid=sysid)
        finally:
            client.close()
        assert sim.proc.poll() is None, "simulator died"
    out = "".join(sim.output)
    stop = [ln for ln in out.splitlines() if "stopped at" in ln][-1]
    inputs = [ln for ln in out.splitlines() if "MAVLink input" in ln][-1]
    got = Counter(_counts(stop.split("dropped", 1)[1])) + Counter(_counts(inputs))
    # The valid commands after the fuzz (and HEARTBEATs from the client) come on top.
    extra = got["received"] - expected["received"]
    assert 0 < extra < 200, (got, expected)
    for key in ("dropped_bad_crc", "dropped_bad_length", "dropped_garbage", "dropped_unknown_id",
                "dropped_other_sysid", "dropped_parser_error"):  # fmt: skip
        assert got[key] == expected[key], (key, got, expected)
    assert 0 < got["datagrams"] - expected["datagrams"] <= extra, (got, expected)
    where = "the GCS socket" if own is None else f"vehicle {own}'s companion link"
    checked = ("every drop counter equals pymavlink's parse of each datagram; "
               "REQUEST_MESSAGE obeyed afterwards")  # fmt: skip
    line = scale.report("simulator", where, expected["datagrams"], fuzz_s, checked)
    return f"{line}; {dict(expected)}"


def test_simulator_links_count_fuzzed_datagrams() -> None:
    """Three simulators at once, one link each: the same work on each, two cores busy."""
    _concurrently(*(lambda links=links: _fuzz_simulator(links)
                    for links in ("vehicle1", "vehicle2", "gcs")))  # fmt: skip


# --------------------------------------------------------------------------- the companion


def _link_expected(messages: list[fz.Parsed], sysid: int) -> Counter[str]:
    """The companion link's counters (estimator/mavlink_link.py) for a parsed stream."""

    def classify(m: fz.Parsed) -> str:
        if m.name == "BAD_DATA":
            return "bad_signature" if "signature" in m.reason else "bad_data"
        if (m.src_system, m.src_component) != (sysid, 1):
            return "other_source"
        if m.name.startswith("UNKNOWN"):
            return "unknown_id"
        if m.target_system not in (None, 0, sysid):
            return "other_target"
        return "received"

    return fz.tally(messages, classify)


# Counts that follow from the bytes alone. How many BAD_DATA pymavlink 2.4.50 makes of the same
# bytes depends on how they were read: the 100,000 datagrams of seed 21 give 212,414 BAD_DATA
# drained one datagram at a time and 209,571 read greedily (every frame identical either way).
_EXACT_KEYS = ("received", "bad_signature", "other_source", "unknown_id", "other_target")


def _assert_bad_data(got: int, drained_each: int) -> None:
    """BAD_DATA counted: within 3 % of the count of a parser drained per datagram."""
    assert abs(got - drained_each) <= 0.03 * drained_each, (got, drained_each)


def _autopilot_heartbeat(sysid: int, custom_mode: int, armed: bool) -> bytes:
    mav = fz.encoder(sysid, 1)
    return mav.heartbeat_encode(2, 3, 129 if armed else 1, custom_mode, 4).pack(mav)


class _TcpAutopilot:
    """A TCP server the companion dials (``tcp:``); it accepts every (re)connection, keeps the
    newest, and discards what the companion sends."""

    def __init__(self) -> None:
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(4)
        self.port = int(self.server.getsockname()[1])
        self.peer: socket.socket | None = None
        self.accepted = 0
        self._closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                sock, _ = self.server.accept()
            except OSError:
                return
            self.peer = sock
            self.accepted += 1
            threading.Thread(target=_discard, args=(sock,), daemon=True).start()

    def send(self, data: bytes) -> None:
        peer = self.peer
        if peer is not None:
            with contextlib.suppress(OSError):  # a reconnect in progress
                peer.sendall(data)

    def send_all(self, chunks: tuple[bytes, ...]) -> None:
        """The chunks in large blocks, on the connection the fuzz starts on (no reconnect in
        the middle: the companion hears from its autopilot all along)."""
        assert self.peer is not None
        fz.send_stream(self.peer, chunks)

    def close(self) -> None:
        self._closed = True
        self.server.close()
        if self.peer is not None:
            self.peer.close()


def _settled(watcher: StatusWatcher, sysid: int, key: str) -> dict[str, Any]:
    """The companion's status once two statuses published after now agree on ``key``."""
    since = time.monotonic()
    box: list[dict[str, Any]] = []

    def stable() -> bool:
        fresh = [b for t, b in watcher.history(sysid) if t > since]
        if len(fresh) >= 2 and fresh[-1][key] == fresh[-2][key]:
            box.append(fresh[-1])
            return True
        return False

    wait_for(stable, 20, f"{key} to settle")
    return box[-1]


def test_companion_autopilot_links_count_fuzzed_datagrams(tmp_path: Path) -> None:
    """A companion on UDP and one on TCP, fuzzed at once with the same 100,000 datagrams."""
    run = fz.telemetry_run()
    _concurrently(
        lambda: _fuzz_companion(tmp_path / "udp", "udp", run),
        lambda: _fuzz_companion(tmp_path / "tcp", "tcp", run),
    )


def _fuzz_companion(tmp_path: Path, transport: str, run: fz.StreamRun) -> str:
    sysid = 1  # the telemetry run's autopilot
    fleet = Fleet.allocate(tmp_path / "run", 1)
    watcher = StatusWatcher(fleet, hub=True)
    tcp = _TcpAutopilot() if transport == "tcp" else None
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        chunks = run.chunks
        expected = _link_expected(list(run.messages), sysid)
        hello, bye = _autopilot_heartbeat(sysid, 0, False), _autopilot_heartbeat(sysid, 4, True)

        def send(data: bytes) -> None:
            if tcp is not None:
                tcp.send(data)
            else:
                udp.sendto(data, ("127.0.0.1", fleet.companion_base))

        url = fleet.mavlink_url(sysid) if tcp is None else f"tcp:127.0.0.1:{tcp.port}"
        proc = fleet.start_companion(sysid, ["--mavlink", url])
        wait_for(lambda: bool(watcher.latest(sysid)), 30, "the companion's status")

        # Control: a valid HEARTBEAT is taken before the fuzz (sent until it is counted).
        def counted_hello() -> bool:
            if watcher.latest(sysid).get("link_counters", {}).get("received", 0) >= 1:
                return True
            send(hello)
            return False

        wait_for(counted_hello, 20, "the first HEARTBEAT counted")
        before = Counter(_settled(watcher, sysid, "link_counters")["link_counters"])
        assert watcher.latest(sysid)["mode"] == 0
        started = time.monotonic()
        if tcp is not None:
            tcp.send_all(chunks)
        else:
            drops = fz.send_paced(
                ("127.0.0.1", fleet.companion_base), chunks, alive=proc.alive, wall_s=90
            )
            assert drops == 0, f"the kernel dropped {drops} datagrams"
        sent_s = time.monotonic() - started
        want = before + expected

        def counted() -> bool:
            got = watcher.latest(sysid).get("link_counters", {})
            return all(got.get(k, 0) >= want[k] for k in _EXACT_KEYS)

        try:
            wait_for(counted, 30, "the companion to count the fuzz")
        except AssertionError:
            got = watcher.latest(sysid).get("link_counters", {})
            raise AssertionError(
                f"sent in {sent_s:.1f} s; counted {got}, want {dict(want)}"
            ) from None
        fuzz_s = time.monotonic() - started
        assert proc.alive(), proc.output()[-3000:]
        # The first HEARTBEAT may complete a frame the fuzz left unfinished (a stream parser
        # keeps it), as an autopilot's 1 Hz HEARTBEAT would: send it until it is taken.
        beats = [0]

        def taken() -> bool:
            if watcher.latest(sysid).get("mode") == 4:
                return True
            send(bye)
            beats[0] += 1
            return False

        wait_for(taken, 20, "mode 4 after the fuzz")
        status = watcher.latest(sysid)
        assert status["armed"] is True
        got = Counter(status["link_counters"])
        for key in _EXACT_KEYS:
            if key != "received":
                assert got[key] == want[key], (key, dict(got), dict(want))
        assert 1 <= got["received"] - want["received"] <= beats[0], (dict(got), dict(want))
        _assert_bad_data(got["bad_data"] - before["bad_data"], expected["bad_data"])
        assert got.get("recv_error", 0) == 0
        assert status["dropped"].get("telemetry_value", 0) > 0, status["dropped"]
        checked = ("received, other source/target, unknown ids exact, BAD_DATA within 3 %; "
                   "the next HEARTBEAT's mode taken")  # fmt: skip
        line = scale.report("companion", f"autopilot link ({transport.upper()})", len(chunks),
                            fuzz_s, checked)  # fmt: skip
        return f"{line} (sent in {sent_s:.1f} s); {dict(got)}; dropped {status['dropped']}"
    finally:
        watcher.close()
        fleet.stop_all()
        udp.close()
        if tcp is not None:
            tcp.close()


def _discard(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        while sock.recv(65536):
            pass


# --------------------------------------------------------------------------- monitor, recorder


def _gcs_expected(messages: list[fz.Parsed]) -> Counter[str]:
    """What a ground-station client (gcs/mavlink_client.py) counts: every frame but BAD_DATA is
    a frame (forwarded, recorded), ids outside the dialect also count as ``unknown_id``."""
    out: Counter[str] = Counter()
    for m in messages:
        if m.name == "BAD_DATA":
            out["bad_data"] += 1
            continue
        out["frames"] += 1
        out["tlog_bytes"] += 8 + m.size  # a tlog entry: 8-byte time stamp, the frame
        if m.name.startswith("UNKNOWN"):
            out["unknown_id"] += 1
    return out


def _around(run: fz.StreamRun, before: list[bytes], after: list[bytes]) -> list[fz.Parsed]:
    """The messages of ``before`` (whole frames: the parser is clean after them), the run and
    ``after``, parsed as one stream."""
    head, errors = fz.parse_stream(before)
    assert errors == 0
    return head + list(run.messages) + run.then(after)


def _gcs_proc(*argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "gcs", *argv],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop(proc: subprocess.Popen[str]) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def _vehicle_heartbeat(sysid: int, armed: bool) -> bytes:
    return _autopilot_heartbeat(sysid, 4 if armed else 0, armed)


# The ground-station client hands every frame to pymavlink's connection and its own views: the
# monitor and the recorder, fuzzed at once, took 94 s for 100,000 datagrams each on this loaded
# 2-core machine (the companions' 100,000 each: 41 s). In CI they get the run's first 50,000,
# the same mix, so the fault stage is not slower than it was with 30,000 each one after the
# other; the full run (HULLWATCH_FAULTS_FULL=1) all 100,000, with the wall bounds scaled.
_GCS_CI = 50_000
_GCS_DATAGRAMS = scale.count(_GCS_CI)


def test_ground_station_clients_count_fuzzed_datagrams(tmp_path: Path) -> None:
    """The monitor and the recorder, fuzzed at once with the same run (50,000 datagrams in CI,
    100,000 in the full run)."""
    run = fz.telemetry_run().prefix(_GCS_DATAGRAMS)
    _concurrently(lambda: _fuzz_monitor(run), lambda: _fuzz_recorder(tmp_path, run))


def _fuzz_monitor(run: fz.StreamRun) -> str:
    port = free_ports(1)[0]
    chunks = run.chunks
    hello, bye = _vehicle_heartbeat(99, False), _vehicle_heartbeat(98, True)
    proc = _gcs_proc("monitor", "--json", "--no-zenoh", "--interval", "0.2",
                     "--request-streams", "0", "--mavlink", f"udpin:127.0.0.1:{port}")  # fmt: skip
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    latest: list[dict[str, Any]] = [{}]

    def snap_until(predicate: Callable[[dict[str, Any]], bool], send: bytes | None) -> int:
        """Read snapshots until one satisfies ``predicate`` (sending ``send`` meanwhile)."""
        sent = 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                latest[0] = json.loads(lines.get(timeout=0.5))
            except queue.Empty:
                assert proc.poll() is None, _stop(proc)
                continue
            if predicate(latest[0]):
                return sent
            if send is not None:
                udp.sendto(send, ("127.0.0.1", port))
                sent += 1
        raise AssertionError(f"monitor: no such snapshot; last {latest[0]}")

    def armed(snap: dict[str, Any], sysid: int) -> bool | None:
        own = [v for v in snap.get("vehicles", []) if v["sysid"] == sysid]
        return bool(own[0]["armed"]) if own else None

    try:
        # Control: the vehicle appears (disarmed) before the fuzz.
        hellos = snap_until(lambda s: armed(s, 99) is False, hello)
        started = time.monotonic()
        drops = fz.send_paced(("127.0.0.1", port), chunks, alive=lambda: proc.poll() is None,
                              wall_s=scale.wall_s(90, _GCS_CI))  # fmt: skip
        assert drops == 0, f"the kernel dropped {drops} datagrams"
        # A vehicle that speaks only after the fuzz shows (armed): pymavlink parses in order, so
        # everything before it has been counted too.
        byes = snap_until(lambda s: armed(s, 98) is True, bye)
        fuzz_s = time.monotonic() - started
        assert proc.poll() is None
        snap = latest[0]
    finally:
        _, err = _stop(proc)
        reader.join(timeout=5)
        udp.close()
    assert "Traceback" not in err, err
    want = _gcs_expected(_around(run, [hello] * hellos, [bye] * byes))
    counters = snap["mavlink_counters"]
    frames = snap["links"][0]["frames"]
    # Snapshots are taken between polls: the last HEARTBEATs may still be on their way.
    assert want["frames"] - byes <= frames <= want["frames"], (frames, dict(want))
    assert counters.get("unknown_id", 0) == want["unknown_id"], (counters, dict(want))
    _assert_bad_data(counters.get("bad_data", 0), want["bad_data"])
    assert counters.get("recv_errors", 0) == 0, counters
    assert counters.get("invalid_values", 0) > 0, counters  # NaN positions, 214° latitudes
    checked = ("frames, unknown ids exact, BAD_DATA within 3 %; a vehicle heard after the "
               "fuzz shows")  # fmt: skip
    line = scale.report("monitor", "`udpin:`", len(chunks), fuzz_s, checked)
    return f"{line}; frames {frames}, {counters}"


def _fuzz_recorder(tmp_path: Path, run: fz.StreamRun) -> str:
    port = free_ports(1)[0]
    chunks = run.chunks
    fuzz_bytes = _gcs_expected(list(run.messages))["tlog_bytes"]
    tlog = tmp_path / "mavlink.tlog"
    proc = _gcs_proc("record", str(tmp_path), "--no-zenoh", "--mavlink",
                     f"udpin:127.0.0.1:{port}")  # fmt: skip
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hello, bye = _vehicle_heartbeat(99, False), _vehicle_heartbeat(98, True)

    def size() -> int:
        assert proc.poll() is None, _stop(proc)
        return tlog.stat().st_size if tlog.exists() else 0

    def until_written(data: bytes, wall_s: float) -> int:
        """Send ``data`` until the tlog ends with it (flushed every second); how often."""
        sent = 0
        deadline = time.monotonic() + wall_s
        while True:
            udp.sendto(data, ("127.0.0.1", port))
            sent += 1
            grew = time.monotonic() + 2.0
            start = size()
            while size() == start and time.monotonic() < grew:
                time.sleep(0.05)
            if tlog.exists() and tlog.read_bytes()[-len(data) :] == data:
                return sent
            assert time.monotonic() < deadline, f"{data.hex()} never recorded"

    try:
        wait_for(lambda: fz.udp_socket_state(port) is not None, 20, "the recorder's socket")
        hellos = until_written(hello, 20)  # control: recorded before the fuzz
        wait_for(lambda: size() == 29 * hellos, 10, "every HEARTBEAT sent recorded")
        started = time.monotonic()
        drops = fz.send_paced(("127.0.0.1", port), chunks, alive=lambda: proc.poll() is None,
                              wall_s=scale.wall_s(90, _GCS_CI))  # fmt: skip
        assert drops == 0, f"the kernel dropped {drops} datagrams"
        # pymavlink keeps what it read and has not parsed yet: the file tells when it is done.
        wait_for(lambda: size() >= 29 * hellos + fuzz_bytes, scale.wall_s(90, _GCS_CI),
                 "the fuzz recorded")  # fmt: skip
        fuzz_s = time.monotonic() - started
        byes = until_written(bye, 20)  # a valid frame after the fuzz is recorded
    finally:
        out, err = _stop(proc)
        udp.close()
    assert proc.returncode == 0 and "Traceback" not in err, err
    want = _gcs_expected(_around(run, [hello] * hellos, [bye] * byes))
    summary = out.strip().splitlines()[-1]
    match = re.search(r"(\d+) packets .*bad data (\d+), unknown ids (\d+)", summary)
    assert match, summary
    packets, bad, unknown = (int(g) for g in match.groups())
    assert packets == want["frames"], (summary, dict(want))
    assert unknown == want["unknown_id"], (summary, dict(want))
    assert tlog.stat().st_size == want["tlog_bytes"]
    _assert_bad_data(bad, want["bad_data"])
    checked = ("frames, unknown ids and the tlog's bytes exact, BAD_DATA within 3 %; a frame "
               "after the fuzz recorded")  # fmt: skip
    line = scale.report("recorder", "`udpin:`", len(chunks), fuzz_s, checked)
    return f"{line}; {summary}"
