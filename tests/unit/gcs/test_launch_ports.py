"""``up``'s ports for a big fleet: no companion link on the GCS port, duplicates named."""

from __future__ import annotations

import socket

from gcs.launch import Ports, port_conflict


def test_twenty_vehicles_have_distinct_ports_off_the_gcs_port() -> None:
    ports = Ports(companion_base=34540, gcs=34550, command=38570, zenoh=37448)
    wanted = ports.wanted(20, monitor=False)
    udp = [p for p, kind, _, _ in wanted if kind == socket.SOCK_DGRAM]
    assert len(udp) == len(set(udp))
    assert 34550 in udp  # listed for the overlap check even without the monitor
    links = [ports.companion_port(i) for i in range(20)]
    assert 34550 not in links and links[-1] == 34560
    assert all(p != 34550 for p, _, what, _ in ports.bound(20, monitor=False) if "GCS" in what)


def test_a_command_port_inside_the_companion_links_is_named() -> None:
    ports = Ports(companion_base=34540, gcs=34550, command=34545, zenoh=37448)
    line = port_conflict(ports, 20, monitor=False)
    assert line is not None
    assert "34545/udp" in line and "companion link of vehicle 6" in line
    assert "--command-port" in line
