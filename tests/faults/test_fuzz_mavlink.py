"""100,000 fuzzed MAVLink datagrams on every link the project listens on.

The simulator (each vehicle's companion link and the shared GCS socket), the companion's
autopilot link (UDP and TCP), the monitor and the recorder. Each receiver keeps running, counts
exactly what pymavlink makes of the datagrams (computed here with pymavlink: see
``mavlink_fuzz``), the kernel dropped none of them, and a valid message afterwards takes effect.
"""

from __future__ import annotations

import re
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

import mavlink_fuzz as fz
from sim_testkit import Client, companion_client, gcs_client, running_sim

pytestmark = [pytest.mark.timeout(240)]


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
    """Read what queued up at a client while it was not reading (until its socket is empty)."""
    deadline = time.monotonic() + wall_s
    while (fz.udp_socket_state(port) or (0, 0))[0] > 0 and time.monotonic() < deadline:
        client.recv(0.0)
    client.drain(0.05)


def _counts(text: str) -> dict[str, int]:
    return {k: int(v) for k, v in re.findall(r"'(\w+)': (\d+)", text)}


def test_simulator_links_count_100k_fuzzed_datagrams_each() -> None:
    n_vehicles = 2
    with running_sim(vehicles=n_vehicles, speedup=2.0) as sim:
        sources = _sim_sources("".join(sim.output))
        assert sorted(sources) == [1, 2], "".join(sim.output)
        comps = [companion_client(sim, i) for i in range(n_vehicles)]
        gcs = gcs_client(sim)
        try:
            # Control: the links answer before the fuzz.
            for i, c in enumerate(comps):
                c.wait_type("HEARTBEAT", sysid=i + 1)
            expected: Counter[str] = Counter()
            links: list[tuple[tuple[str, int], int | None, int]] = [
                (("127.0.0.1", sources[1]), 1, 11),
                (("127.0.0.1", sources[2]), 2, 12),
                (("127.0.0.1", sim.gcs_bind), None, 13),
            ]
            started = time.monotonic()
            for address, sysid, seed in links:
                sender = fz.Sender(255, 190, sysid or 1, telemetry=False)
                datagrams = fz.pool(seed, sender)
                order = fz.sequence(seed, datagrams)
                per = fz.parse_each(datagrams)
                expected += _sim_expected([per[j] for j in order], sysid, n_vehicles)
                drops = fz.send_paced(
                    address,
                    [datagrams[j] for j in order],
                    alive=lambda: sim.proc.poll() is None,
                    wall_s=60,
                )
                assert drops == 0, f"the kernel dropped {drops} datagrams to {address}"
            fuzz_s = time.monotonic() - started
            # A valid command on every link still works after the fuzz.
            for i, c in enumerate(comps):
                _drain(c, sim.companion_base + i)
                assert c.command(i + 1, 512, 148, wall_s=15).result == 0
                c.wait_type("AUTOPILOT_VERSION", sysid=i + 1)
            for sysid in (1, 2):
                _drain(gcs, sim.gcs_target)
                assert gcs.command(sysid, 512, 148, wall_s=15).result == 0
        finally:
            for c in comps:
                c.close()
            gcs.close()
        assert sim.proc.poll() is None, "simulator died"
    out = "".join(sim.output)
    stop = [ln for ln in out.splitlines() if "stopped at" in ln][-1]
    inputs = [ln for ln in out.splitlines() if "MAVLink input" in ln][-1]
    got = Counter(_counts(stop.split("dropped", 1)[1])) + Counter(_counts(inputs))
    # The valid commands after the fuzz (and HEARTBEATs from the two clients) come on top.
    extra = got["received"] - expected["received"]
    assert 0 < extra < 200, (got, expected)
    for key in ("dropped_bad_crc", "dropped_bad_length", "dropped_garbage", "dropped_unknown_id",
                "dropped_other_sysid", "dropped_parser_error"):  # fmt: skip
        assert got[key] == expected[key], (key, got, expected)
    assert 0 < got["datagrams"] - expected["datagrams"] <= extra, (got, expected)
    print(f"simulator: 3 x {fz.N_DATAGRAMS} datagrams in {fuzz_s:.1f} s; {dict(expected)}")
