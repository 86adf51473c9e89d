"""The pure MAVLink 2 signature check and the passphrase → key derivation."""

from __future__ import annotations

import argparse
import hashlib
import os

os.environ.setdefault("MAVLINK20", "1")

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from estimator.core import cli_values
from estimator.core.signing import PASSPHRASE_ENV, check_frame, is_signed, key_from_passphrase

KEY = bytes(range(32))
NOW = 1_000_000_000_000  # 10 µs units since 2015


class _NoFile:
    def write(self, data: bytes) -> None:
        return None


def _frame(key: bytes | None, timestamp: int, link_id: int = 3) -> bytes:
    mav = mavlink2.MAVLink(_NoFile(), srcSystem=7, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = timestamp
    return bytes(mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))


def test_known_vector_and_mavproxy_agree() -> None:
    # SHA-256("abc"), the FIPS 180-2 example.
    vector = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert key_from_passphrase("abc").hex() == vector
    signing_module = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    for text in ("abc", "hullwatch fleet passphrase", "x" * 100):
        mavproxy_key = signing_module.SigningModule.passphrase_to_key(None, text)
        assert key_from_passphrase(text) == mavproxy_key == hashlib.sha256(text.encode()).digest()
    with pytest.raises(ValueError, match="empty"):
        key_from_passphrase("")


def test_check_frame_ok_wrong_key_replay_and_stale_stream() -> None:
    frame = _frame(KEY, NOW + 5)
    assert is_signed(frame) and not is_signed(_frame(None, 0))
    first = check_frame(frame, KEY, {}, NOW)
    assert first.verdict == "ok" and first.stream == (3, 7, 1) and first.timestamp_10us == NOW + 5
    seen = {first.stream: first.timestamp_10us}
    assert check_frame(frame, KEY, seen, NOW).verdict == "replayed"  # the same frame again
    assert check_frame(_frame(KEY, NOW + 6), KEY, seen, NOW).verdict == "ok"  # newer: fine
    assert check_frame(frame, bytes(32), {}, NOW).verdict == "bad_signature"
    altered = bytearray(frame)
    altered[10] ^= 1
    assert check_frame(altered, KEY, {}, NOW).verdict == "bad_signature"
    # A new stream at most a minute behind the receiver's clock is accepted, older is a replay.
    assert check_frame(_frame(KEY, NOW - 5_000_000), KEY, {}, NOW).verdict == "ok"
    assert check_frame(_frame(KEY, NOW - 7_000_000), KEY, {}, NOW).verdict == "replayed"
    # A forged frame with a future timestamp is bad_signature, whatever the stream's state.
    assert check_frame(_frame(bytes(32), NOW + 10**9), KEY, seen, NOW).verdict == "bad_signature"


def _args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli_values.add_signing_arguments(parser)
    return parser.parse_args(argv)


def test_key_file_passphrase_and_environment(tmp_path: Path) -> None:
    key_file = tmp_path / "k"
    key_file.write_bytes(KEY.hex().encode())
    read = Path.read_bytes
    env = {PASSPHRASE_ENV: "abc"}
    assert cli_values.signing_key_from_args(_args([]), read_bytes=read, environ={}) is None
    assert cli_values.signing_key_from_args(_args([]), read_bytes=read, environ=env) == (
        key_from_passphrase("abc")
    )
    flag = _args(["--signing-passphrase", "p"])
    assert cli_values.signing_key_from_args(flag, read_bytes=read, environ=env) == (
        key_from_passphrase("p")
    )
    from_file = _args(["--signing-key", str(key_file)])
    assert cli_values.signing_key_from_args(from_file, read_bytes=read, environ=env) == KEY
    with pytest.raises(ValueError, match="empty"):
        cli_values.signing_key_from_args(_args([]), read_bytes=read, environ={PASSPHRASE_ENV: ""})
    with pytest.raises(SystemExit):  # mutually exclusive
        _args(["--signing-key", str(key_file), "--signing-passphrase", "p"])
