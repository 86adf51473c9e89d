"""The ports the tests hand out: disjoint between pytest-xdist workers, never twice in one
worker, and outside the range the kernel numbers ports from."""

from __future__ import annotations

import itertools
import socket
from pathlib import Path

import pytest
from sim_testkit import PORT_RANGE, free_port_block, free_ports, worker_port_range


def test_worker_shares_are_disjoint_and_cover_the_range() -> None:
    shares = [worker_port_range(f"gw{i}", "3") for i in range(3)]
    assert shares[0][0] == PORT_RANGE[0] and shares[-1][1] <= PORT_RANGE[1]
    for (_, hi), (lo, _) in itertools.pairwise(shares):
        assert hi <= lo
    assert worker_port_range("gw0", "1") == PORT_RANGE


def test_the_range_is_below_the_kernels_ephemeral_ports() -> None:
    path = Path("/proc/sys/net/ipv4/ip_local_port_range")
    if not path.exists():
        pytest.skip("no /proc/sys/net/ipv4/ip_local_port_range")
    low = int(path.read_text().split()[0])
    assert PORT_RANGE[1] <= low, (PORT_RANGE, low)


def test_no_port_is_handed_out_twice() -> None:
    lo, hi = worker_port_range()
    given = free_ports(300) + free_ports(300, socket.SOCK_STREAM)
    assert len(set(given)) == len(given)
    assert all(lo <= p < hi for p in given)
    base = free_port_block(3, 10, socket.SOCK_STREAM)
    later = free_ports(50)
    # The block's whole span is used up, the ports between its members included.
    assert not set(later) & set(range(base, base + 30))
    assert not set(given) & set(range(base, base + 30))


def test_a_port_someone_holds_is_skipped() -> None:
    # Control: the next port is handed out when nobody holds it.
    first = free_ports(1)[0]
    expected = first + 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", expected + 1))
        assert free_ports(1)[0] == expected  # nothing in the way: the very next port
        assert free_ports(1)[0] == expected + 2  # the held one is skipped
