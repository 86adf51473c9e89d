"""``hullwatch-gcs track``'s query loop: a cmd query that gets no answer is asked again.

The bus here stands in for Zenoh only to lose a query on demand (the real round trip is
tests/integration/test_peer_bus.py and test_companion_commands.py): a lost query blocks for
the timeout it was given, as ``PeerBus.query`` does when nothing answers.
"""

from __future__ import annotations

import time

import pytest

from estimator import wire
from gcs.commands import _QUERY_ATTEMPT_S, _query_all

FLEET = "retry"


class _LossyBus:
    """Loses the first ``lose`` queries (each blocks for its whole timeout), answers the rest."""

    def __init__(self, lose: int) -> None:
        self.lose = lose
        self.timeouts_s: list[float] = []

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        assert key == wire.key_cmd(FLEET, 1)
        self.timeouts_s.append(timeout_s)
        if len(self.timeouts_s) <= self.lose:
            time.sleep(timeout_s)
            return []
        return [wire.encode_reply(True, f"{wire.decode_command(payload)}: accepted")]


def _track(bus: _LossyBus, window_s: float) -> int:
    payload = wire.encode_command("track start")
    deadline = time.monotonic() + window_s
    return _query_all(bus, FLEET, [1], payload, "track start", "hullwatch-gcs", deadline)  # type: ignore[arg-type]


@pytest.mark.timeout(30)
def test_a_lost_query_is_asked_again_within_the_timeout(capsys: pytest.CaptureFixture[str]) -> None:
    bus = _LossyBus(lose=1)
    assert _track(bus, window_s=2.5 * _QUERY_ATTEMPT_S) == 0
    assert len(bus.timeouts_s) == 2
    assert bus.timeouts_s[0] == pytest.approx(_QUERY_ATTEMPT_S)
    assert "sysid 1: track start: accepted" in capsys.readouterr().out


@pytest.mark.timeout(30)
def test_a_query_never_answered_is_a_timeout_at_the_deadline(
    capsys: pytest.CaptureFixture[str],
) -> None:
    bus = _LossyBus(lose=10**6)
    started = time.monotonic()
    assert _track(bus, window_s=1.5 * _QUERY_ATTEMPT_S) != 0
    assert time.monotonic() - started < 1.5 * _QUERY_ATTEMPT_S + 2.0
    assert len(bus.timeouts_s) >= 2 and max(bus.timeouts_s) <= _QUERY_ATTEMPT_S
    assert "no reply to 'track start'" in capsys.readouterr().err
