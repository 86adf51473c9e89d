"""The companion's MAVLink adapter against a scripted fake autopilot on loopback UDP:
filtering by sysid/component, stack identification, stream requests with the
REQUEST_DATA_STREAM fallback, command acknowledgements, setpoint encodings and their sequence
numbers, the own HEARTBEAT, staleness, and signing."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink import mavutil
from sim_testkit import free_ports

from estimator.mavlink_link import (
    HULLWATCH_PRODUCT_ID,
    HULLWATCH_VENDOR_ID,
    LinkMessage,
    MavlinkLink,
    Stack,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

M = mavutil.mavlink
KEY = bytes(range(32))


class FakeAutopilot:
    """pymavlink ``udpout`` peers posing as autopilot (1, 1) and strangers."""

    def __init__(self, port: int, key: bytes | None = None) -> None:
        self.port = port
        self.conns: dict[tuple[int, int], Any] = {}
        self.key = key

    def as_(self, sysid: int, compid: int) -> Any:
        if (sysid, compid) not in self.conns:
            conn = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{self.port}", source_system=sysid, source_component=compid
            )
            if self.key is not None:
                conn.setup_signing(self.key, sign_outgoing=True)
            self.conns[(sysid, compid)] = conn
        return self.conns[(sysid, compid)]

    def heartbeat(self, sysid: int = 1, compid: int = 1, autopilot: int = 3) -> None:
        self.as_(sysid, compid).mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, autopilot, 0, 4, 4)

    def recv(self, sysid: int = 1, compid: int = 1, wall_s: float = 3.0) -> list[Any]:
        conn, out = self.as_(sysid, compid), []
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            msg = conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                if out:
                    return out
                continue
            out.append(msg)
        return out

    def close(self) -> None:
        for conn in self.conns.values():
            conn.close()


@pytest.fixture
def pair() -> Iterator[tuple[MavlinkLink, FakeAutopilot]]:
    port = free_ports(1)[0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1)
    fake = FakeAutopilot(port)
    yield link, fake
    link.close()
    fake.close()


def poll_until(
    link: MavlinkLink, cond: Callable[[list[LinkMessage]], bool], wall_s: float = 3.0
) -> list[LinkMessage]:
    seen: list[LinkMessage] = []
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        seen += link.poll()
        if cond(seen):
            return seen
        link.wait(0.02)
    raise AssertionError(f"condition not met; saw {[m.name for m in seen]}")


def test_only_the_autopilot_component_of_its_sysid_is_kept(
    pair: tuple[MavlinkLink, FakeAutopilot],
) -> None:
    link, fake = pair
    fake.heartbeat(255, 190)  # a ground station
    fake.heartbeat(2, 1)  # another vehicle
    fake.heartbeat(1, 100)  # a camera on our vehicle
    fake.heartbeat(1, 1)
    seen = poll_until(link, lambda s: any(m.name == "HEARTBEAT" for m in s))
    assert all((m.src_system, m.src_component) == (1, 1) for m in seen)
    deadline = time.monotonic() + 5.0  # the three others may still be in the socket
    while link.counters.get("other_source", 0) < 3 and time.monotonic() < deadline:
        seen += link.poll()
        link.wait(0.02)
    assert link.counters.get("other_source", 0) == 3
    assert all((m.src_system, m.src_component) == (1, 1) for m in seen)


def test_identification_by_heartbeat_and_autopilot_version(
    pair: tuple[MavlinkLink, FakeAutopilot],
) -> None:
    link, fake = pair
    assert link.identify() is None
    fake.heartbeat(autopilot=3)
    poll_until(link, lambda s: bool(s))
    assert link.identify() is None  # still asking for AUTOPILOT_VERSION
    requests = fake.recv()
    asked = [m for m in requests if m.get_type() == "COMMAND_LONG" and m.command == 512]
    assert asked and asked[0].param1 == 148 and asked[0].target_system == 1
    fake.as_(1, 1).mav.autopilot_version_send(
        0, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, HULLWATCH_VENDOR_ID, HULLWATCH_PRODUCT_ID, 1
    )
    poll_until(link, lambda s: any(m.name == "AUTOPILOT_VERSION" for m in s))
    assert link.identify() is Stack.HULLWATCH


@pytest.mark.parametrize(("autopilot", "stack"), [(3, Stack.ARDUPILOT), (12, Stack.PX4)])
def test_a_real_stack_without_the_hullwatch_ids(autopilot: int, stack: Stack) -> None:
    port = free_ports(1)[0]
    now = [0.0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, clock=lambda: now[0])
    fake = FakeAutopilot(port)
    try:
        fake.heartbeat(autopilot=autopilot)
        poll_until(link, lambda s: bool(s))
        assert link.identify() is None
        now[0] = 4.9
        assert link.identify() is None  # still asking (lossy links lose some requests)
        now[0] = 5.5  # no AUTOPILOT_VERSION within 5 s: go by HEARTBEAT.autopilot
        assert link.identify() is stack
    finally:
        link.close()
        fake.close()


def test_streams_fall_back_to_request_data_stream_when_refused(
    pair: tuple[MavlinkLink, FakeAutopilot],
) -> None:
    link, fake = pair
    fake.heartbeat()
    poll_until(link, lambda s: bool(s))
    link.request_streams({"ATTITUDE": 10.0, "SYSTEM_TIME": 5.0})
    got = [m for m in fake.recv() if m.get_type() == "COMMAND_LONG"]
    intervals = {int(m.param1): m.param2 for m in got if m.command == 511}
    assert intervals == {30: pytest.approx(100_000), 2: pytest.approx(200_000)}
    fake.as_(1, 1).mav.command_ack_send(511, M.MAV_RESULT_UNSUPPORTED)
    poll_until(link, lambda s: any(m.name == "COMMAND_ACK" for m in s))
    link.check_streams()
    fallback = [m for m in fake.recv() if m.get_type() == "REQUEST_DATA_STREAM"]
    assert {(m.req_stream_id, m.req_message_rate, m.start_stop) for m in fallback} == {
        (10, 10, 1),
        (12, 5, 1),
    }


def test_commands_track_their_ack_and_setpoints_carry_their_sequence(
    pair: tuple[MavlinkLink, FakeAutopilot],
) -> None:
    link, fake = pair
    fake.heartbeat()
    poll_until(link, lambda s: bool(s))
    link.command(400, 1)
    assert link.command_result(400) is None
    fake.as_(1, 1).mav.command_ack_send(400, M.MAV_RESULT_TEMPORARILY_REJECTED)
    poll_until(link, lambda s: any(m.name == "COMMAND_ACK" for m in s))
    assert link.command_result(400) == M.MAV_RESULT_TEMPORARILY_REJECTED
    link.send_heartbeat()
    expected = link.next_seq()
    seq_rates = link.send_rates((0.1, -0.2, 0.3), 0.25)
    seq_velocity = link.send_velocity((1.0, -2.0, 0.5), 0.1)
    assert seq_rates == expected and seq_velocity == (expected + 1) % 256
    got = fake.recv()
    by_type = {m.get_type(): m for m in got}
    hb = by_type["HEARTBEAT"]
    assert hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER and hb.get_srcComponent() == 191
    att = by_type["SET_ATTITUDE_TARGET"]
    assert att.type_mask == 128 and att.get_seq() == seq_rates
    assert (att.body_roll_rate, att.body_pitch_rate, att.body_yaw_rate) == pytest.approx(
        (0.1, -0.2, 0.3)
    )
    assert att.thrust == pytest.approx(0.25) and att.target_system == 1
    pos = by_type["SET_POSITION_TARGET_LOCAL_NED"]
    assert pos.type_mask == 1479 and pos.coordinate_frame == M.MAV_FRAME_LOCAL_NED
    assert (pos.vx, pos.vy, pos.vz, pos.yaw_rate) == pytest.approx((1.0, -2.0, 0.5, 0.1))
    assert pos.get_seq() == seq_velocity


def test_link_goes_stale_after_a_second_of_silence() -> None:
    port = free_ports(1)[0]
    now = [10.0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, clock=lambda: now[0])
    fake = FakeAutopilot(port)
    try:
        assert link.stale
        fake.heartbeat()
        poll_until(link, lambda s: bool(s))
        assert not link.stale
        now[0] = 11.2
        assert link.stale
        assert not link.maybe_reconnect()  # a UDP socket is not reopened
    finally:
        link.close()
        fake.close()


def test_signed_link_rejects_unsigned_and_accepts_signed() -> None:
    port = free_ports(1)[0]
    link = MavlinkLink(f"udpin:127.0.0.1:{port}", sysid=1, signing_key=KEY)
    unsigned = FakeAutopilot(port)
    try:
        unsigned.heartbeat()
        time.sleep(0.2)
        assert link.poll() == []
        signed = FakeAutopilot(port, key=KEY)
        try:
            signed.heartbeat()
            seen = poll_until(link, lambda s: any(m.name == "HEARTBEAT" for m in s))
            assert seen
        finally:
            signed.close()
    finally:
        link.close()
        unsigned.close()
