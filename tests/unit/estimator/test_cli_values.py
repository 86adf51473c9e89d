"""The shared command-line value parsers: good values pass, bad ones give one short reason."""

from __future__ import annotations

import argparse

import pytest

from estimator.core import cli_values


@pytest.mark.parametrize(
    ("parser", "text", "value"),
    [
        (cli_values.positive_float, "2.5", 2.5),
        (cli_values.non_negative_float, "0", 0.0),
        (cli_values.finite_float, "-3", -3.0),
        (cli_values.integer_in(1, 250), "250", 250),
        (cli_values.integer_in(0), "0", 0),
        (cli_values.port, "65535", 65535),
    ],
)
def test_good_values(parser, text: str, value: float) -> None:  # type: ignore[no-untyped-def]
    assert parser(text) == value


@pytest.mark.parametrize(
    ("parser", "text", "reason"),
    [
        (cli_values.positive_float, "0", "> 0"),
        (cli_values.positive_float, "nan", "finite"),
        (cli_values.positive_float, "inf", "finite"),
        (cli_values.positive_float, "ten", "not a number"),
        (cli_values.non_negative_float, "-0.1", ">= 0"),
        (cli_values.integer_in(1, 250, what="sysid"), "251", "sysid 251 must be in [1, 250]"),
        (cli_values.integer_in(1, 250), "2.5", "not an integer"),
        (cli_values.integer_in(0, 50, unit=" Hz"), "51", "[0, 50] Hz"),
        (cli_values.integer_in(0, what="seed"), "-1", "seed -1 must be >= 0"),
        (cli_values.port, "70000", "port 70000"),
    ],
)
def test_bad_values_give_one_short_reason(parser, text: str, reason: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(argparse.ArgumentTypeError) as exc:
        parser(text)
    message = str(exc.value)
    assert reason in message and "\n" not in message


def test_signing_key_raw_hex_and_bad() -> None:
    raw = bytes(range(32))
    assert cli_values.signing_key(raw, "k") == raw
    assert cli_values.signing_key((raw.hex() + "\n").encode(), "k") == raw
    for bad in (b"short", b"z" * 64, bytes(33)):
        with pytest.raises(ValueError, match="k: a signing key must be"):
            cli_values.signing_key(bad, "k")


def test_origin() -> None:
    o = cli_values.origin("-35.363262, 149.165237, 584")
    assert (o.lat_deg, o.lon_deg, o.alt_m) == (-35.363262, 149.165237, 584.0)
    for bad, why in [
        ("-35.36,149.16", "LAT,LON,ALT"),
        ("-35.36,149.16,nan", "finite"),
        ("95,149.16,0", "lat"),
        ("1,2,3,4", "LAT,LON,ALT"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError, match=why):
            cli_values.origin(bad)
