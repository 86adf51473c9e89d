"""Pure parts of gcs.mavlink_client: mode tables, sequence-number loss, URL checks."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs.mavlink_client import (
    AckResult,
    SequenceLoss,
    UrlError,
    known_mode_names,
    mode_name,
    mode_request,
    parse_url,
)

ARDUPILOT = 3
PX4 = 12


@pytest.mark.parametrize(
    ("name", "number"),
    [("STABILIZE", 0), ("ACRO", 1), ("ALT_HOLD", 2), ("AUTO", 3), ("GUIDED", 4), ("LOITER", 5),
     ("RTL", 6), ("CIRCLE", 7), ("LAND", 9), ("POSHOLD", 16), ("SMART_RTL", 21)],
)  # fmt: skip
def test_arducopter_modes_both_ways(name: str, number: int) -> None:
    assert mode_name(ARDUPILOT, number) == name
    req = mode_request(ARDUPILOT, name.lower())
    assert req.custom_mode == number
    assert req.base_mode == 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert req.params == (1.0, float(number), 0.0)


def test_unknown_numbers_and_names() -> None:
    assert mode_name(ARDUPILOT, 8) == "MODE(8)"  # 8 is unused in ArduCopter
    assert mode_name(ARDUPILOT, 4, base_mode=0) == "BASE(0)"
    with pytest.raises(ValueError, match="unknown ArduCopter mode 'OFFBOARD'"):
        mode_request(ARDUPILOT, "OFFBOARD")
    with pytest.raises(ValueError, match="unknown PX4 mode 'GUIDED'"):
        mode_request(PX4, "GUIDED")


def test_px4_main_and_sub_modes() -> None:
    # custom_mode = main << 16 | sub << 24 (hand-computed values).
    assert mode_name(PX4, 6 << 16) == "OFFBOARD"  # 393216
    assert mode_name(PX4, 0x03040000) == "AUTO.LOITER"  # main 4, sub 3
    assert mode_name(PX4, 0x05040000) == "AUTO.RTL"
    assert mode_name(PX4, 3 << 16) == "POSCTL"
    assert mode_name(PX4, 0x07040000) == "AUTO.7"  # unknown sub mode of a known main mode
    req = mode_request(PX4, "auto.land")
    assert req.custom_mode == 0x06040000
    assert req.params == (1.0, 4.0, 6.0)
    assert "OFFBOARD" in known_mode_names() and "GUIDED" in known_mode_names()


def test_sequence_loss_hand_cases() -> None:
    loss = SequenceLoss()
    assert [loss.update(s) for s in (10, 11, 12)] == [0, 0, 0]
    assert loss.update(15) == 2  # 13, 14 missing
    assert loss.update(15) == 0  # a duplicate is not 255 losses
    assert (loss.received, loss.lost) == (5, 2)
    assert loss.loss_fraction == pytest.approx(2 / 7)


def test_sequence_loss_wraps_at_256() -> None:
    loss = SequenceLoss()
    assert [loss.update(s) for s in (254, 255, 0, 1)] == [0, 0, 0, 0]
    assert loss.update(250) == 248  # 2 … 249 missing
    loss2 = SequenceLoss()
    loss2.update(250)
    assert loss2.update(2) == 7  # 251 … 255, 0, 1
    assert SequenceLoss().loss_fraction == 0.0


@given(st.integers(0, 255), st.lists(st.integers(0, 254), max_size=30))
def test_sequence_loss_counts_exactly_what_was_skipped(start: int, skips: list[int]) -> None:
    """Send a stream, drop ``skip`` packets before each delivered one: lost = sum(skips)."""
    loss = SequenceLoss()
    seq = start
    loss.update(seq)
    for skip in skips:
        seq = (seq + skip + 1) % 256
        assert loss.update(seq) == skip
    assert loss.lost == sum(skips)
    assert loss.received == len(skips) + 1


@pytest.mark.parametrize(
    ("text", "kind", "host", "port"),
    [
        ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
        ("udpout:127.0.0.1:18570", "udpout", "127.0.0.1", 18570),
        ("tcp:localhost:5760", "tcp", "localhost", 5760),
        ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0),
        ("/dev/ttyUSB0,57600", "serial", "/dev/ttyUSB0", 0),
    ],
)
def test_parse_good_urls(text: str, kind: str, host: str, port: int) -> None:
    url = parse_url(text)
    assert (url.kind, url.host, url.port) == (kind, host, port)
    if kind == "serial":
        assert url.baud == 57600


@pytest.mark.parametrize(
    "text",
    ["", "udpout:127.0.0.1", "udpout:127.0.0.1:0", "udpin:host:99999", "tcp::5760",
     "udpin:1.2.3.4:x", "foo:1.2.3.4:5", "nonsense", "/dev/ttyUSB0,fast", "udp:a b:1"],
)  # fmt: skip
def test_parse_bad_urls(text: str) -> None:
    with pytest.raises(UrlError) as info:
        parse_url(text)
    assert "\n" not in str(info.value)


def test_ack_result_names() -> None:
    assert AckResult(1, 400, 0).accepted
    assert AckResult(1, 400, 1).result_name == "TEMPORARILY_REJECTED"
    assert AckResult(1, 400, None).result_name == "TIMEOUT"
    assert not AckResult(1, 400, None).accepted
