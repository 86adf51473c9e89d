"""Properties of estimator.core.mavlink_url: pymavlink's and MAVSDK's spellings of one endpoint
parse to the same value, the normalised text parses back to it, and any text either parses or
raises UrlError (one line)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator.core.mavlink_url import MavlinkUrl, UrlError, parse_sysid, parse_url

hosts = st.one_of(
    st.from_regex(r"[a-z][a-z0-9-]{0,15}(\.[a-z][a-z0-9-]{0,10}){0,2}", fullmatch=True),
    st.tuples(*[st.integers(0, 255)] * 4).map(lambda t: ".".join(map(str, t))),
)
ports = st.integers(1, 65535)
bauds = st.sampled_from([9600, 57600, 115200, 921600, 1500000])
devices = st.one_of(
    st.from_regex(r"/dev/tty(USB|ACM|S|AMA)[0-9]{1,2}", fullmatch=True),
    st.integers(1, 99).map(lambda n: f"COM{n}"),
)


def _same(url: MavlinkUrl) -> None:
    assert parse_url(url.text) == url


@given(hosts, ports)
def test_udp_listen_spellings_agree(host: str, port: int) -> None:
    forms = [f"udpin:{host}:{port}", f"udp:{host}:{port}", f"udpin://{host}:{port}",
             f"udp://{host}:{port}", f"{host}:{port}"]  # fmt: skip
    urls = {parse_url(f) for f in forms}
    assert urls == {MavlinkUrl("udpin", host, port, 0, f"udpin:{host}:{port}")}
    _same(urls.pop())


@given(ports)
def test_listen_without_host_is_every_interface(port: int) -> None:
    for form in (f"udp://:{port}", f"udpin://:{port}", f"udpin::{port}", f"tcpin://:{port}"):
        url = parse_url(form)
        assert (url.host, url.port, url.listens) == ("0.0.0.0", port, True)
        _same(url)


@given(st.sampled_from(["udpout", "tcp", "tcpin"]), hosts, ports)
def test_network_spellings_agree(kind: str, host: str, port: int) -> None:
    a, b = parse_url(f"{kind}:{host}:{port}"), parse_url(f"{kind}://{host}:{port}")
    assert a == b
    assert (a.kind, a.host, a.port, a.connection) == (kind, host, port, f"{kind}:{host}:{port}")
    _same(a)


@given(devices, bauds)
def test_serial_spellings_agree(device: str, baud: int) -> None:
    a, b = parse_url(f"{device},{baud}"), parse_url(f"serial://{device}:{baud}")
    assert a == b
    assert (a.kind, a.connection, a.baud, a.baud_or(1)) == ("serial", device, baud, baud)
    _same(a)
    plain = parse_url(device)
    assert (plain.baud, plain.baud_or(57600), plain.connection) == (0, 57600, device)
    _same(plain)


@given(st.text(max_size=40))
def test_any_text_parses_or_raises_one_line(text: str) -> None:
    try:
        url = parse_url(text)
    except UrlError as exc:
        assert "\n" not in str(exc)
        assert str(exc).startswith("MAVLink URL")
    else:
        _same(url)


@given(st.integers(-1000, 1000))
def test_sysid_range(value: int) -> None:
    if 1 <= value <= 255:
        assert parse_sysid(str(value)) == value
    else:
        with pytest.raises(UrlError, match=r"\[1, 255\]"):
            parse_sysid(str(value))


@pytest.mark.parametrize(
    "text",
    ["", "udpout:127.0.0.1", "udpout:127.0.0.1:0", "udpin:host:99999", "tcp::5760",
     "udpout://:14550", "tcp://host", "serial://", "serial:///dev/ttyUSB0:fast", "ws://a:1",
     "udpin:1.2.3.4:x", "foo:1.2.3.4:5", "nonsense", "/dev/ttyUSB0,fast", "udp:a b:1"],
)  # fmt: skip
def test_bad_urls(text: str) -> None:
    with pytest.raises(UrlError) as info:
        parse_url(text)
    assert "\n" not in str(info.value)
