"""``--link tcp`` (ArduPilot SITL's ports) and MAVLink 2 signing (``--signing-key``)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from sim_testkit import Client, companion_client, gcs_client, running_sim

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

M = mavutil.mavlink


def test_tcp_link_serves_each_vehicle_on_5760_plus_10i() -> None:
    with running_sim(vehicles=2, link="tcp", speedup=10.0) as sim:
        assert sim.tcp_base is not None
        for i in (0, 1):
            c = Client(
                f"tcp:127.0.0.1:{sim.tcp_base + 10 * i}", source_system=255, source_component=190
            )
            try:
                hb = c.wait_type("HEARTBEAT", sysid=i + 1)
                assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
                msgs = c.collect(sysid=i + 1, sim_s=2.0)
                assert {m.get_srcSystem() for m in msgs} == {i + 1}  # one vehicle per port
                att = [m for m in msgs if m.get_type() == "ATTITUDE"]
                assert len(att) >= 15  # ≥ 10 Hz over 2 s of sim time
                ack = c.command(i + 1, M.MAV_CMD_DO_SET_MODE, 1, 4)
                assert ack.result == 0
                c.wait_type("HEARTBEAT", sysid=i + 1, cond=lambda m: m.custom_mode == 4)
            finally:
                c.close()
        # A client that reconnects is served again.
        c = Client(f"tcp:127.0.0.1:{sim.tcp_base}", source_system=255, source_component=190)
        try:
            assert c.command(1, M.MAV_CMD_DO_SET_MODE, 1, 0).result == 0
        finally:
            c.close()


def _signed(url: str, key: bytes | None, sysid: int = 255) -> Client:
    c = Client(url, source_system=sysid, source_component=190)
    if key is not None:
        c.conn.setup_signing(key, sign_outgoing=True)
    return c


def test_signing_required_on_every_link(tmp_path: Path) -> None:
    key = os.urandom(32)
    key_file = tmp_path / "key.bin"
    key_file.write_bytes(key)
    with running_sim(vehicles=2, speedup=10.0, extra=["--signing-key", str(key_file)]) as sim:
        good = _signed(f"udpin:127.0.0.1:{sim.gcs_target}", key)
        try:
            hb = good.wait_type("HEARTBEAT", sysid=2)
            assert hb._signed  # what the simulator sends is signed
            assert good.conn.mav.signing.badsig_count == 0
            assert good.command(2, M.MAV_CMD_DO_SET_MODE, 1, 5).result == 0
            good.wait_type("HEARTBEAT", sysid=2, cond=lambda m: m.custom_mode == 5)
        finally:
            good.close()
        # Unsigned and wrongly signed commands are rejected: no ACK, no mode change.
        for bad_key in (None, os.urandom(32)):
            bad = _signed(f"udpin:127.0.0.1:{sim.gcs_target}", bad_key)
            if bad_key is None:
                # Without a key the client ignores the signatures it receives.
                bad.wait_type("HEARTBEAT", sysid=2)
            else:
                bad.conn.mav.signing.allow_unsigned_callback = lambda *a: True
                bad.wait(lambda m: True, sysid=2, wall_s=5)
            try:
                bad.mav.command_long_send(2, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
                with pytest.raises(AssertionError):
                    bad.wait(lambda m: m.get_type() == "COMMAND_ACK", sysid=2, wall_s=1.0)
            finally:
                bad.close()
        # The companion link is signed too.
        comp = companion_client(sim, 0)
        comp.conn.setup_signing(key, sign_outgoing=True)
        try:
            assert comp.wait_type("ATTITUDE", sysid=1)._signed
            assert comp.command(1, M.MAV_CMD_GET_HOME_POSITION).result == 0
        finally:
            comp.close()
        check = _signed(f"udpin:127.0.0.1:{sim.gcs_target}", key)
        try:
            hb = check.wait_type("HEARTBEAT", sysid=2)
            assert hb.custom_mode == 5  # the rejected DO_SET_MODE(4) did nothing
        finally:
            check.close()
        time.sleep(0.2)
    out = sim.stop()
    assert "dropped_bad_signature" in out


def test_gcs_port_with_no_listener_is_harmless() -> None:
    """Nobody on the GCS target port: the simulator keeps serving the companion link."""
    with running_sim(vehicles=1, speedup=10.0) as sim:
        c = companion_client(sim, 0)
        try:
            msgs = c.collect(sysid=1, sim_s=3.0)
            assert sum(m.get_type() == "HEARTBEAT" for m in msgs) >= 2
        finally:
            c.close()
        g = gcs_client(sim)  # and a GCS that comes later is served
        try:
            g.wait_type("HEARTBEAT", sysid=1)
        finally:
            g.close()
