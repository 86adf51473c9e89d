"""MAVLink 2 signing end to end (real processes, loopback UDP, Zenoh peer mode).

A simulator keyed with ``--signing-passphrase`` and two companions (one with the flag, one with
the passphrase in ``HULLWATCH_SIGNING_PASSPHRASE``) fly together; then unsigned, wrongly signed
and replayed frames (a frame signed with the right key sent again, and a right-key frame whose
timestamp is two minutes old) are injected into companion 1's MAVLink socket and into the
simulator's GCS socket. Each side rejects every one of them and counts it by reason, exactly: the
companion in its status on Zenoh (``link_counters``), the simulator in its drop report.
"""

from __future__ import annotations

import ast
import os

os.environ.setdefault("MAVLINK20", "1")

import socket
import time
from pathlib import Path
from typing import Any

import pytest
from companion_testkit import Fleet, StatusWatcher, wait_for
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from estimator.core.signing import PASSPHRASE_ENV, key_from_passphrase

pytestmark = [pytest.mark.integration]

PASSPHRASE = "hullwatch fleet passphrase"
KEY = key_from_passphrase(PASSPHRASE)
WRONG_KEY = key_from_passphrase("not the fleet passphrase")
N_UNSIGNED, N_WRONG, N_REPLAYS = 4, 5, 6
EXPECTED_COMPANION = {"unsigned": N_UNSIGNED, "bad_signature": N_WRONG, "replayed": N_REPLAYS + 1}
EXPECTED_SIM = {
    "dropped_unsigned": N_UNSIGNED,
    "dropped_bad_signature": N_WRONG,
    "dropped_replayed": N_REPLAYS + 1,
}


class _NoFile:
    def write(self, data: bytes) -> None:
        return None


def _now_10us() -> int:
    return int((time.time() - 1_420_070_400) * 100_000)


def _heartbeats(
    key: bytes | None, link_id: int, n: int, timestamp_10us: int | None = None
) -> list[bytes]:
    """``n`` HEARTBEATs of a ground station (250, 190), signed with ``key`` if given."""
    mav = mavlink2.MAVLink(_NoFile(), srcSystem=250, srcComponent=190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = _now_10us() if timestamp_10us is None else timestamp_10us
    msg = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    return [bytes(msg.pack(mav)) for _ in range(n)]


def _inject(port: int) -> None:
    """The attack frames, one datagram each, to 127.0.0.1:port."""
    good = _heartbeats(KEY, 77, 1)[0]
    frames = [
        *_heartbeats(None, 0, N_UNSIGNED),
        *_heartbeats(WRONG_KEY, 78, N_WRONG, _now_10us() + 10**9),  # a future timestamp too
        good,  # accepted once …
        *[good] * N_REPLAYS,  # … then captured and sent again
        *_heartbeats(KEY, 79, 1, _now_10us() - 120 * 100_000),  # a new stream, 2 min old
    ]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for frame in frames:
            sock.sendto(frame, ("127.0.0.1", port))
            time.sleep(0.002)  # no burst for the receive buffers of a busy machine


def _sim_drops(log: str) -> dict[str, int]:
    """The counts in the simulator's last drop report line."""
    lines = [line for line in log.splitlines() if "dropped" in line and "bad messages" in line]
    if not lines:
        return {}
    counts: dict[str, int] = ast.literal_eval(lines[-1][lines[-1].index("{") :])
    return counts


def _signing_counts(counters: dict[str, Any], names: dict[str, int]) -> dict[str, int]:
    return {name: int(counters.get(name, 0)) for name in names}


@pytest.mark.timeout(90)
def test_signed_fleet_flies_and_rejects_unsigned_wrong_and_replayed(tmp_path: Path) -> None:
    fleet = Fleet.allocate(tmp_path / "run", 2)
    watcher = None
    saved = os.environ.get(PASSPHRASE_ENV)
    try:
        fleet.start_sim(
            ["--start", "airborne", "--speedup", "2", "--signing-passphrase", PASSPHRASE]
        )
        fleet.start_companion(
            1, ["--trackers", "2", "--autostart", "--signing-passphrase", PASSPHRASE]
        )
        os.environ[PASSPHRASE_ENV] = PASSPHRASE  # inherited by companion 2 only
        try:
            fleet.start_companion(2, ["--trackers", "2", "--autostart"])
        finally:
            if saved is None:
                del os.environ[PASSPHRASE_ENV]
            else:
                os.environ[PASSPHRASE_ENV] = saved
        watcher = StatusWatcher(fleet)
        for sysid in (1, 2):
            wait_for(
                lambda s=sysid: watcher.latest(s).get("engagement") == "streaming",
                45,
                f"companion {sysid} streaming over the signed link",
            )
        # Nothing rejected while flying with the right key on every side.
        assert _signing_counts(
            watcher.latest(1)["link_counters"], EXPECTED_COMPANION
        ) == dict.fromkeys(EXPECTED_COMPANION, 0)

        _inject(fleet.companion_base)  # companion 1's udpin socket
        assert fleet.gcs_bind is not None
        _inject(fleet.gcs_bind)  # the simulator's GCS socket

        wait_for(
            lambda: (
                _signing_counts(watcher.latest(1)["link_counters"], EXPECTED_COMPANION)
                == EXPECTED_COMPANION
            ),
            20,
            f"companion counts {EXPECTED_COMPANION}",
        )
        assert fleet.sim is not None
        wait_for(
            lambda: _signing_counts(_sim_drops(fleet.sim.output()), EXPECTED_SIM) == EXPECTED_SIM,
            30,
            f"simulator drop report {EXPECTED_SIM}",
        )
        # Still exact (nothing counted twice) in a later status, and both still fly.
        seen = len(watcher.history(1))
        wait_for(lambda: len(watcher.history(1)) > seen + 2, 10, "newer statuses")
        latest = watcher.latest(1)
        assert _signing_counts(latest["link_counters"], EXPECTED_COMPANION) == EXPECTED_COMPANION
        assert latest["engagement"] == "streaming", latest
        assert watcher.latest(2)["engagement"] == "streaming"
        assert _signing_counts(
            watcher.latest(2)["link_counters"], EXPECTED_COMPANION
        ) == dict.fromkeys(EXPECTED_COMPANION, 0)
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()
    logs = fleet.logs()
    assert "Traceback" not in logs, logs
    assert "sig mismatch" not in logs
