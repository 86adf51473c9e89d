"""estimator.mavlink_resync: a parser that skips junk at C speed returns exactly the messages
pymavlink's own robust parser returns, for any bytes cut into any pieces."""

from __future__ import annotations

import os
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from estimator.core.mavlink_resync import resync_fast


class _Null:
    def write(self, data: bytes) -> None:
        return None


def _parser(fast: bool) -> Any:
    mav = mavlink2.MAVLink(_Null(), srcSystem=0, srcComponent=0)
    mav.robust_parsing = True
    return resync_fast(mav) if fast else mav


_ENC = mavlink2.MAVLink(_Null(), srcSystem=1, srcComponent=1)
_FRAMES = [
    _ENC.heartbeat_encode(2, 3, 129, 4, 4).pack(_ENC),
    _ENC.attitude_encode(1000, 0.1, 0.2, 0.3, 0, 0, 0).pack(_ENC),
    _ENC.local_position_ned_encode(1000, 1.0, 2.0, 3.0, 0, 0, 0).pack(_ENC),
    _ENC.statustext_encode(6, b"x" * 50).pack(_ENC),
    _ENC.heartbeat_encode(2, 3, 1, 0, 4).pack(_ENC, force_mavlink1=True),
]

_piece = st.one_of(
    st.binary(max_size=300),  # junk (with stray magic bytes now and then)
    st.sampled_from(_FRAMES),
    st.builds(lambda f, n: f[:n], st.sampled_from(_FRAMES), st.integers(1, 60)),  # truncated
    st.builds(  # a flipped bit: bad CRC or length
        lambda f, i, b: f[:i] + bytes([f[i] ^ (1 << b)]) + f[i + 1 :],
        st.sampled_from(_FRAMES),
        st.integers(1, 16),
        st.integers(0, 7),
    ),
)


def _parsed(mav: Any, chunks: list[bytes]) -> list[tuple[str, bytes, str]]:
    out: list[tuple[str, bytes, str]] = []
    for data in chunks:
        for m in mav.parse_buffer(data) or []:
            out.append((m.get_type(), bytes(m.get_msgbuf()), str(getattr(m, "reason", ""))))
    while (m := mav.parse_char(b"")) is not None:
        out.append((m.get_type(), bytes(m.get_msgbuf()), str(getattr(m, "reason", ""))))
    return out


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(_piece, max_size=6).map(b"".join), max_size=12))
def test_the_same_messages_as_pymavlink(chunks: list[bytes]) -> None:
    plain, fast = _parser(False), _parser(True)
    assert _parsed(fast, chunks) == _parsed(plain, chunks)
    assert (fast.buf[fast.buf_index :], fast.expected_length) == (
        plain.buf[plain.buf_index :],
        plain.expected_length,
    )
    assert fast.total_receive_errors == plain.total_receive_errors
    assert fast.total_packets_received == plain.total_packets_received


def test_junk_is_one_bad_prefix_up_to_the_next_magic_byte() -> None:
    mav = _parser(True)
    junk = bytes(range(0x20, 0x80)) * 10
    messages = mav.parse_buffer(junk + _FRAMES[0]) or []
    assert [m.get_type() for m in messages] == ["BAD_DATA", "HEARTBEAT"]
    assert bytes(messages[0].get_msgbuf()) == junk
