"""hullwatch-sim against real pymavlink clients on loopback UDP: identity, streams, per-link
rates, commands and their results, parameters, setpoints (both encodings), the GUID_TIMEOUT
failsafe, sequence numbers, several vehicles on one GCS port, udpout commands."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from pymavlink import mavutil
from sim_testkit import Client, SimProcess, companion_client, gcs_client, start_sim

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

M = mavutil.mavlink
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
EPOCH_S = 1_767_225_600  # the paper scenario's epoch_unix_s


@pytest.fixture(scope="module")
def multirotor() -> Iterator[SimProcess]:
    sim = start_sim(vehicles=2, speedup=10.0, extra=["--vehicle-model", "multirotor"])
    yield sim
    out = sim.stop()
    assert "stopped at" in out, out


@pytest.fixture(scope="module")
def unicycle() -> Iterator[SimProcess]:
    sim = start_sim(vehicles=2, speedup=10.0, extra=["--start", "airborne"])
    yield sim
    sim.stop()


@pytest.fixture
def gcs(multirotor: SimProcess) -> Iterator[Client]:
    c = gcs_client(multirotor)
    c.wait_type("HEARTBEAT", sysid=1)
    yield c
    c.close()


@pytest.fixture
def comp(multirotor: SimProcess) -> Iterator[Client]:
    c = companion_client(multirotor, 0)
    c.wait_type("HEARTBEAT", sysid=1)
    yield c
    c.close()


def rate_hz(messages: list, mtype: str) -> float:
    stamps = [m.time_boot_ms for m in messages if m.get_type() == mtype]
    assert len(stamps) >= 3, f"too few {mtype}"
    return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)


# --------------------------------------------------------------------------- identity, streams


def test_heartbeat_looks_like_arducopter_for_every_vehicle(gcs: Client) -> None:
    for sysid in (1, 2):
        hb = gcs.wait_type("HEARTBEAT", sysid=sysid)
        assert hb.get_srcComponent() == 1
        assert hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == 0  # STABILIZE at boot
        assert hb.system_status == M.MAV_STATE_STANDBY


def test_companion_link_streams_at_least_10_hz(comp: Client) -> None:
    msgs = comp.collect(sysid=1, sim_s=3.0)
    types = {m.get_type() for m in msgs}
    for needed in ("SYS_STATUS", "SYSTEM_TIME", "GPS_RAW_INT", "GPS_GLOBAL_ORIGIN"):
        assert needed in types
    for mtype in ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert rate_hz(msgs, mtype) == pytest.approx(10.0, rel=0.1)
    assert all(m.get_srcSystem() == 1 for m in msgs)  # the companion link carries one vehicle


def test_system_time_is_epoch_plus_sim_time(comp: Client) -> None:
    st = comp.wait_type("SYSTEM_TIME", sysid=1)
    assert st.time_unix_usec - st.time_boot_ms * 1000 == EPOCH_S * 1_000_000


def test_each_vehicle_has_its_own_origin_at_home(gcs: Client) -> None:
    o1 = gcs.wait_type("GPS_GLOBAL_ORIGIN", sysid=1, wall_s=15)
    o2 = gcs.wait_type("GPS_GLOBAL_ORIGIN", sysid=2, wall_s=15)
    assert o1.latitude == o2.latitude
    east_m = (
        (o2.longitude - o1.longitude)
        * 1e-7
        * math.pi
        / 180
        * 6378137
        * math.cos(math.radians(o1.latitude * 1e-7))
    )
    assert east_m == pytest.approx(5.0, abs=0.05)  # homes 5 m apart on a line
    for sysid in (1, 2):
        lp = gcs.wait_type("LOCAL_POSITION_NED", sysid=sysid)
        assert (lp.x, lp.y, lp.z) == (0.0, 0.0, 0.0)  # on the ground at home
        gp = gcs.wait_type("GLOBAL_POSITION_INT", sysid=sysid)
        assert gp.relative_alt == 0


def test_sequence_numbers_contiguous_per_sysid_and_link(gcs: Client) -> None:
    last: dict[int, int] = {}
    gaps = 0
    count = 0
    deadline = time.monotonic() + 10
    while count < 400 and time.monotonic() < deadline:
        m = gcs.recv(0.1)
        if m is None or m.get_srcComponent() != 1:
            continue
        sysid, seq = m.get_srcSystem(), m.get_seq()
        if sysid in last and seq != (last[sysid] + 1) % 256:
            gaps += 1
        last[sysid] = seq
        count += 1
    assert count >= 400 and set(last) == {1, 2}
    assert gaps == 0


def test_set_message_interval_is_per_link(
    multirotor: SimProcess, gcs: Client, comp: Client
) -> None:
    ack = comp.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 500_000)
    assert ack.result == ACCEPTED
    try:
        comp.drain()
        gcs.drain()
        assert rate_hz(comp.collect(sysid=1, sim_s=3.0), "ATTITUDE") == pytest.approx(2.0, rel=0.15)
        assert rate_hz(gcs.collect(sysid=1, sim_s=3.0), "ATTITUDE") == pytest.approx(4.0, rel=0.15)
        ack = comp.command(1, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
        assert ack.result == ACCEPTED
        mi = comp.wait_type("MESSAGE_INTERVAL", sysid=1)
        assert mi.interval_us == 500_000
        bad = comp.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, 1e5)
        assert bad.result == UNSUPPORTED
    finally:
        comp.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0)
    comp.drain()
    assert rate_hz(comp.collect(sysid=1, sim_s=2.0), "ATTITUDE") == pytest.approx(10.0, rel=0.1)


def test_request_data_stream_changes_gcs_rates(gcs: Client) -> None:
    gcs.mav.request_data_stream_send(2, 1, M.MAV_DATA_STREAM_POSITION, 1, 1)
    try:
        gcs.drain()
        msgs = gcs.collect(sysid=2, sim_s=4.0)
        assert rate_hz(msgs, "GLOBAL_POSITION_INT") == pytest.approx(1.0, rel=0.2)
        assert rate_hz(msgs, "ATTITUDE") == pytest.approx(4.0, rel=0.15)  # other group untouched
    finally:
        gcs.mav.request_data_stream_send(2, 1, M.MAV_DATA_STREAM_POSITION, 4, 1)


# --------------------------------------------------------------------------- requests


def test_autopilot_version_names_hullwatch(gcs: Client) -> None:
    ack = gcs.command(2, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACCEPTED
    assert (ack.target_system, ack.target_component) == (255, 190)
    av = gcs.wait_type("AUTOPILOT_VERSION", sysid=2)
    assert (av.vendor_id, av.product_id) == (0x4857, 0x5349)
    caps = av.capabilities
    assert caps & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert caps & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert caps & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert not caps & M.MAV_PROTOCOL_CAPABILITY_FTP  # refused, so not claimed
    assert not caps & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT


def test_home_position_two_ways(gcs: Client) -> None:
    ack = gcs.command(1, M.MAV_CMD_GET_HOME_POSITION)
    assert ack.result == ACCEPTED
    home = gcs.wait_type("HOME_POSITION", sysid=1)
    origin = gcs.wait_type("GPS_GLOBAL_ORIGIN", sysid=1, wall_s=15)
    assert (home.latitude, home.longitude) == (origin.latitude, origin.longitude)
    ack = gcs.command(1, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == ACCEPTED
    gcs.wait_type("HOME_POSITION", sysid=1)
    ack = gcs.command(1, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    assert ack.result == ACCEPTED  # any streamed message
    assert gcs.command(1, M.MAV_CMD_REQUEST_MESSAGE, 9999).result == UNSUPPORTED
    assert gcs.command(1, 31999).result == UNSUPPORTED  # unknown command


@pytest.mark.parametrize("mission_type", [0, 1, 2])
def test_mission_request_list_is_empty(gcs: Client, mission_type: int) -> None:
    gcs.mav.mission_request_list_send(1, 1, mission_type)
    mc = gcs.wait_type("MISSION_COUNT", sysid=1, cond=lambda m: m.mission_type == mission_type)
    assert mc.count == 0 and mc.target_system == 255


def test_mavftp_is_refused_cleanly(gcs: Client) -> None:
    payload = [0] * 251
    payload[0:2] = [7, 0]  # seq 7
    payload[3] = 4  # OpenFileRO
    name = b"@PARAM/param.pck"
    payload[4] = len(name)
    payload[12 : 12 + len(name)] = list(name)
    gcs.mav.file_transfer_protocol_send(0, 1, 1, payload)
    reply = gcs.wait_type("FILE_TRANSFER_PROTOCOL", sysid=1)
    data = bytes(reply.payload)
    assert int.from_bytes(data[0:2], "little") == 8
    assert data[3] == 129  # NAK
    assert data[5] == 4  # of OpenFileRO
    assert data[12] == 10  # FileNotFound


# --------------------------------------------------------------------------- parameters


def test_param_list_read_set(gcs: Client) -> None:
    gcs.mav.param_request_list_send(2, 1)
    values: dict[str, object] = {}
    deadline = time.monotonic() + 10
    count = None
    while time.monotonic() < deadline and (count is None or len(values) < count):
        m = gcs.recv(0.1)
        if m is not None and m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 2:
            values[m.param_id] = m
            count = m.param_count
    assert count is not None and len(values) == count
    assert sorted(v.param_index for v in values.values()) == list(range(count))  # type: ignore[attr-defined]
    sysid = values["MAV_SYSID"]
    assert sysid.param_value == 2.0 and sysid.param_type == M.MAV_PARAM_TYPE_INT16  # type: ignore[attr-defined]
    assert values["DISARM_DELAY"].param_value == 10.0  # type: ignore[attr-defined]  # C cast, not bytewise
    assert values["GUID_TIMEOUT"].param_type == M.MAV_PARAM_TYPE_REAL32  # type: ignore[attr-defined]

    gcs.mav.param_request_read_send(2, 1, b"GUID_TIMEOUT", -1)
    pv = gcs.wait_type("PARAM_VALUE", sysid=2, cond=lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv.param_value == pytest.approx(3.0)
    gcs.mav.param_set_send(2, 1, b"GUID_TIMEOUT", 4.5, M.MAV_PARAM_TYPE_REAL32)
    pv = gcs.wait_type("PARAM_VALUE", sysid=2, cond=lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv.param_value == pytest.approx(4.5)
    gcs.mav.param_set_send(2, 1, b"GUID_TIMEOUT", -3.0, M.MAV_PARAM_TYPE_REAL32)  # refused
    pv = gcs.wait_type("PARAM_VALUE", sysid=2, cond=lambda m: m.param_id == "GUID_TIMEOUT")
    assert pv.param_value == pytest.approx(4.5)
    gcs.mav.param_set_send(2, 1, b"GUID_TIMEOUT", 3.0, M.MAV_PARAM_TYPE_REAL32)
    gcs.wait_type("PARAM_VALUE", sysid=2, cond=lambda m: m.param_value == pytest.approx(3.0))


# --------------------------------------------------------------------------- commands and rules


def set_param(c: Client, sysid: int, name: str, value: float) -> None:
    c.mav.param_set_send(sysid, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    c.wait_type("PARAM_VALUE", sysid=sysid, cond=lambda m: m.param_id == name)


def heartbeat(c: Client, sysid: int, cond=None, **kw):  # type: ignore[no-untyped-def]
    return c.wait_type("HEARTBEAT", sysid=sysid, cond=cond, **kw)


def is_armed(m) -> bool:  # type: ignore[no-untyped-def]
    return bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)


def test_arming_rules_readiness_and_disarm_delay(gcs: Client) -> None:
    set_param(gcs, 2, "HW_READY_DELAY", 3000.0)
    try:
        ack = gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack.result == TEMP_REJECTED
        assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196).result == ACCEPTED
        assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ACCEPTED
    finally:
        set_param(gcs, 2, "HW_READY_DELAY", 0.0)
    assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, math.nan).result == DENIED
    set_param(gcs, 2, "DISARM_DELAY", 2.0)
    try:
        assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
        armed_at = gcs.sim_s(2)
        heartbeat(gcs, 2, is_armed)
        text = gcs.wait_type("STATUSTEXT", sysid=2, cond=lambda m: "DISARM_DELAY" in m.text)
        assert text is not None
        hb = heartbeat(gcs, 2, lambda m: not is_armed(m), sim_s=5)
        assert gcs.sim_s(2) - armed_at == pytest.approx(2.0, abs=1.2)
        assert hb.system_status == M.MAV_STATE_STANDBY
    finally:
        set_param(gcs, 2, "DISARM_DELAY", 10.0)
    # Not armable in LAND.
    assert gcs.command(2, M.MAV_CMD_DO_SET_MODE, 1, 9).result == ACCEPTED
    assert gcs.command(2, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == FAILED
    assert gcs.command(2, M.MAV_CMD_DO_SET_MODE, 1, 0).result == ACCEPTED


def test_modes_by_command_and_set_mode(gcs: Client) -> None:
    assert gcs.command(2, M.MAV_CMD_DO_SET_MODE, 1, 5).result == ACCEPTED
    heartbeat(gcs, 2, lambda m: m.custom_mode == 5)
    assert gcs.command(2, M.MAV_CMD_DO_SET_MODE, 1, 3).result == UNSUPPORTED  # AUTO
    gcs.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    ack = gcs.wait_type("COMMAND_ACK", sysid=2, cond=lambda m: m.command == 11)
    assert ack.result == ACCEPTED
    heartbeat(gcs, 2, lambda m: m.custom_mode == 4 and m.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED)
    assert gcs.command(2, M.MAV_CMD_DO_SET_MODE, 1, 0).result == ACCEPTED


def test_commands_for_other_sysids_are_ignored(gcs: Client) -> None:
    gcs.mav.command_long_send(9, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
    with pytest.raises(AssertionError):
        gcs.wait(lambda m: m.get_type() == "COMMAND_ACK", wall_s=1.0, what="ack")


def test_udpout_client_commands_while_14550_is_held(multirotor: SimProcess, gcs: Client) -> None:
    other = Client(
        f"udpout:127.0.0.1:{multirotor.gcs_bind}", source_system=254, source_component=190
    )
    try:
        other.mav.heartbeat_send(6, 8, 0, 0, 0)
        ack = other.command(2, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == ACCEPTED and ack.target_system == 254
        other.wait_type("AUTOPILOT_VERSION", sysid=2)
    finally:
        other.close()


def test_takeoff_velocity_setpoints_timeout_and_land(gcs: Client, comp: Client) -> None:
    # Takeoff only armed in GUIDED.
    assert comp.command(1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == FAILED
    assert comp.command(1, M.MAV_CMD_DO_SET_MODE, 1, 4).result == ACCEPTED
    assert comp.command(1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10).result == FAILED
    assert comp.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == ACCEPTED
    # COMMAND_INT takeoff: z is param7.
    comp.mav.command_int_send(1, 1, 0, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 10.0)
    ack = comp.wait_type("COMMAND_ACK", sysid=1, cond=lambda m: m.command == 22)
    assert ack.result == ACCEPTED
    comp.wait_type("GLOBAL_POSITION_INT", sysid=1, cond=lambda m: m.relative_alt > 9500, sim_s=20)
    comp.wait_type("STATUSTEXT", sysid=1, cond=lambda m: "Takeoff complete" in m.text, sim_s=20)

    # Velocity setpoints (mask 3527, LOCAL_NED): the vehicle follows.
    def send(vx: float, mask: int = 3527, frame: int = M.MAV_FRAME_LOCAL_NED) -> None:
        comp.mav.set_position_target_local_ned_send(
            0, 1, 1, frame, mask, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0.0
        )

    deadline = time.monotonic() + 15
    reached = False
    while time.monotonic() < deadline and not reached:
        send(2.0)
        m = comp.recv(0.02)
        reached = m is not None and m.get_type() == "LOCAL_POSITION_NED" and m.vx > 1.9
    assert reached

    # Velocity + yaw rate (1479) and velocity + yaw angle (2503).
    def send_yaw(mask: int, yaw: float, yaw_rate: float) -> None:
        comp.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0.0, 0, 0, 0, 0, 0, yaw, yaw_rate
        )

    rates: list[float] = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(rates) < 10:
        send_yaw(1479, 0.0, 0.5)
        m = comp.recv(0.02)
        if m is not None and m.get_type() == "ATTITUDE" and m.get_srcSystem() == 1:
            rates.append(m.yawspeed)
    assert rates[-1] == pytest.approx(0.5, abs=0.01)
    yaw = None
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (yaw is None or abs(yaw - 2.0) > 0.01):
        send_yaw(2503, 2.0, 0.0)
        m = comp.recv(0.02)
        if m is not None and m.get_type() == "ATTITUDE" and m.get_srcSystem() == 1:
            yaw = m.yaw
    assert yaw == pytest.approx(2.0, abs=0.01)
    # A position mask is ignored with one STATUSTEXT.
    send(2.0, mask=3576)
    comp.wait_type("STATUSTEXT", sysid=1, cond=lambda m: "type_mask 3576" in m.text)
    # BODY_NED velocity is accepted too.
    send(2.0, frame=M.MAV_FRAME_BODY_NED)
    # Stop sending: GUID_TIMEOUT (3 s sim) → hold, still GUIDED, said in a STATUSTEXT.
    stopped_at = comp.sim_s(1)
    comp.wait_type("STATUSTEXT", sysid=1, cond=lambda m: "holding" in m.text, sim_s=8)
    assert comp.sim_s(1) - stopped_at == pytest.approx(3.0, abs=0.6)
    comp.wait_type("LOCAL_POSITION_NED", sysid=1, cond=lambda m: abs(m.vx) < 0.05, sim_s=10)
    heartbeat(comp, 1, lambda m: m.custom_mode == 4 and is_armed(m))
    # Disarming in flight is refused; LAND descends and disarms.
    assert comp.command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == FAILED
    assert comp.command(1, M.MAV_CMD_NAV_LAND).result == ACCEPTED
    heartbeat(comp, 1, lambda m: m.custom_mode == 9)
    heartbeat(comp, 1, lambda m: not is_armed(m), sim_s=40, wall_s=15)
    lp = comp.wait_type("LOCAL_POSITION_NED", sysid=1)
    assert lp.z == pytest.approx(0.0, abs=0.06)
    assert comp.command(1, M.MAV_CMD_DO_SET_MODE, 1, 0).result == ACCEPTED


# --------------------------------------------------------------------------- unicycle


@pytest.fixture
def ucomp(unicycle: SimProcess) -> Iterator[Client]:
    c = companion_client(unicycle, 1)
    c.wait_type("HEARTBEAT", sysid=2)
    yield c
    c.close()


def test_airborne_start_and_rate_setpoints(ucomp: Client) -> None:
    hb = heartbeat(ucomp, 2)
    assert hb.custom_mode == 4 and is_armed(hb) and hb.system_status == M.MAV_STATE_ACTIVE
    gp = ucomp.wait_type("GLOBAL_POSITION_INT", sysid=2)
    assert gp.relative_alt == pytest.approx(10_000, abs=50)  # paper_safe: max(−50, 10) m

    def send(thrust: float, r: float, mask: int = 128) -> None:
        ucomp.mav.set_attitude_target_send(0, 2, 1, mask, [1, 0, 0, 0], 0.0, 0.0, r, thrust)

    speeds: list[float] = []
    yaw_rates: list[float] = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and len(speeds) < 20:
        send(0.5, 0.2)
        m = ucomp.recv(0.02)
        if m is not None and m.get_srcSystem() == 2:
            if m.get_type() == "LOCAL_POSITION_NED" and ucomp.sim_s(2) > 0:
                speeds.append(math.hypot(m.vx, m.vy))
            if m.get_type() == "ATTITUDE":
                yaw_rates.append(m.yawspeed)
    # thrust 0.5 → v = 0 + 0.5·(10 − 0) = 5 m/s; r = 0.2 rad/s.
    assert speeds[-1] == pytest.approx(5.0, rel=0.02)
    assert yaw_rates[-1] == pytest.approx(0.2, rel=0.02)
    # Velocity targets are for the multirotor: ignored, said once.
    ucomp.mav.set_position_target_local_ned_send(0, 2, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
    ucomp.wait_type("STATUSTEXT", sysid=2, cond=lambda m: "needs multirotor" in m.text)
    # Outside GUIDED setpoints are ignored.
    assert ucomp.command(2, M.MAV_CMD_DO_SET_MODE, 1, 5).result == ACCEPTED
    send(1.0, 0.0)
    ucomp.wait_type("STATUSTEXT", sysid=2, cond=lambda m: "not in GUIDED" in m.text)
    ucomp.wait_type("LOCAL_POSITION_NED", sysid=2, cond=lambda m: abs(m.vx) + abs(m.vy) < 1e-6)


def test_rtl_returns_home_and_lands(unicycle: SimProcess) -> None:
    c = companion_client(unicycle, 0)
    try:
        c.wait_type("HEARTBEAT", sysid=1)
        c.mav.param_set_send(1, 1, b"LAND_SPEED", 200, M.MAV_PARAM_TYPE_INT16)
        c.wait_type("PARAM_VALUE", sysid=1, cond=lambda m: m.param_value == 200)
        assert c.command(1, M.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == ACCEPTED
        heartbeat(c, 1, lambda m: m.custom_mode == 6)
        c.wait_type(
            "STATUSTEXT", sysid=1, cond=lambda m: "home reached" in m.text, sim_s=60, wall_s=20
        )
        heartbeat(c, 1, lambda m: not is_armed(m), sim_s=60, wall_s=20)
        lp = c.wait_type("LOCAL_POSITION_NED", sysid=1)
        assert math.hypot(lp.x, lp.y) < 0.6 and lp.z == pytest.approx(0.0, abs=0.06)
    finally:
        c.close()
