"""Ground station commands to a signed simulator: with the fleet's passphrase (from the
environment) they are answered; unsigned they are dropped and counted by the simulator; with
another key the ground station rejects everything the simulator sends."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
from sim_testkit import REPO, SimProcess, start_sim

from estimator.core.signing import PASSPHRASE_ENV

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

PASSPHRASE = "ground station passphrase"


def gcs(*argv: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if k != PASSPHRASE_ENV}
    return subprocess.run(
        [sys.executable, "-m", "gcs", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        env={**clean, "PYTHONUNBUFFERED": "1", **env},
    )


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    s = start_sim(vehicles=1, speedup=2.0, extra=["--signing-passphrase", PASSPHRASE])
    try:
        yield s
    finally:
        s.stop()


def test_signed_commands_are_answered_and_unsigned_ones_dropped(sim: SimProcess) -> None:
    url = f"udpout:127.0.0.1:{sim.gcs_bind}"
    argv = ("disarm", "--sysid", "1", "--mavlink", url, "--timeout", "5")
    signed = gcs(*argv, env={PASSPHRASE_ENV: PASSPHRASE})
    assert signed.returncode == 0, signed.stderr  # the COMMAND_ACK came back
    # Unsigned: the ground station (no key) hears the simulator, but its command is dropped.
    unsigned = gcs(*argv, env={})
    assert unsigned.returncode == 4 and "timeout" in unsigned.stderr, unsigned.stderr
    assert "no vehicle heard" not in unsigned.stderr, unsigned.stderr
    # Another key: the ground station rejects every frame of the simulator, so hears nobody.
    wrong = gcs(*argv, "--signing-passphrase", "another passphrase", env={})
    assert wrong.returncode == 4 and "no vehicle heard" in wrong.stderr, wrong.stderr
    # Both (the unsigned and the wrongly signed commands) in the simulator's drop report.
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and sim.drain is not None:
        out = "".join(sim.output)
        if "dropped_unsigned" in out and "dropped_bad_signature" in out:
            break
        time.sleep(0.1)
    out = sim.stop() if sim.drain is None else "".join(sim.output)
    assert "dropped_unsigned" in out and "dropped_bad_signature" in out, out[-2000:]
