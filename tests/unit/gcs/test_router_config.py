"""gcs.router: the secure config writers and the resolver behind ``--check-config`` (no sockets)."""

from __future__ import annotations

import json
import stat
from pathlib import Path
from typing import Any

import pytest

from gcs.router import (
    RouterSetupError,
    register,
    resolve,
    secure_config,
    write_config,
    write_dictionary,
)


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """Placeholder PEM files: the resolver checks they are readable, not what they hold."""
    names = ("ca.pem", "router.pem", "router.key", "uav1.pem", "uav1.key", "users.txt")
    paths = {name: tmp_path / name for name in names}
    for path in paths.values():
        path.write_text("placeholder\n")
    return paths


def _router(files: dict[str, Path], **overrides: Any) -> dict[str, Any]:
    arguments: dict[str, Any] = dict(
        ca=files["ca.pem"],
        cert=files["router.pem"],
        key=files["router.key"],
        dictionary_file=files["users.txt"],
        listen=["tls/0.0.0.0:7447"],
    )
    arguments.update(overrides)
    return secure_config("router", **arguments)


def test_router_config_has_tls_mtls_and_dictionary(files: dict[str, Path]) -> None:
    config = _router(files)
    assert config["mode"] == "router"
    assert config["listen"] == {"endpoints": ["tls/0.0.0.0:7447"]}
    assert config["scouting"] == {"multicast": {"enabled": False}}
    tls = config["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == str(files["ca.pem"])
    assert tls["listen_certificate"] == str(files["router.pem"])
    assert tls["listen_private_key"] == str(files["router.key"])
    assert tls["enable_mtls"] is True
    assert config["transport"]["auth"] == {"usrpwd": {"dictionary_file": str(files["users.txt"])}}


def test_client_config_presents_certificate_and_credentials(files: dict[str, Path]) -> None:
    config = secure_config(
        "client",
        ca=files["ca.pem"],
        cert=files["uav1.pem"],
        key=files["uav1.key"],
        user="uav1",
        password="pw",
        connect=["tls/router.example.org:7447"],
        connect_timeout_ms=10_000,
    )
    assert config["mode"] == "client"
    assert "listen" not in config
    assert config["connect"] == {"endpoints": ["tls/router.example.org:7447"], "timeout_ms": 10_000}
    tls = config["transport"]["link"]["tls"]
    assert "listen_certificate" not in tls
    assert tls["connect_certificate"] == str(files["uav1.pem"])
    assert tls["connect_private_key"] == str(files["uav1.key"])
    assert tls["enable_mtls"] is True
    assert config["transport"]["auth"]["usrpwd"] == {"user": "uav1", "password": "pw"}


def test_plain_config_has_no_transport_section() -> None:
    config = secure_config("router", mtls=False, listen=["tcp/0.0.0.0:7447"])
    assert config == {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": ["tcp/0.0.0.0:7447"]},
    }


@pytest.mark.parametrize(
    ("role", "overrides", "field"),
    [
        ("server", {}, "role"),
        ("router", {"key": None}, "key"),
        ("router", {"cert": None, "key": None}, "cert"),
        ("router", {"ca": None}, "ca"),
        ("router", {"user": "u"}, "password"),
        ("router", {"user": "a:b", "password": "p"}, "user"),
        ("router", {"password": "two\nlines", "user": "u"}, "password"),
        ("router", {"listen": ["tls/0.0.0.0"]}, "listen"),
        ("router", {"listen": "tls/0.0.0.0:7447"}, "listen"),
        ("router", {"connect": ["nope"]}, "connect"),
        ("router", {"mtls": 1}, "mtls"),
        ("router", {"connect_timeout_ms": -5}, "connect_timeout_ms"),
        ("router", {"ca": ""}, "ca"),
        ("client", {}, "dictionary_file"),
        ("client", {"dictionary_file": None, "cert": None, "key": None}, "cert"),
        ("client", {"dictionary_file": None, "ca": None, "connect": ["tls/h:1"]}, "ca"),
    ],
)
def test_bad_arguments_name_the_field(
    files: dict[str, Path], role: Any, overrides: dict[str, Any], field: str
) -> None:
    arguments: dict[str, Any] = dict(
        ca=files["ca.pem"],
        cert=files["router.pem"],
        key=files["router.key"],
        dictionary_file=files["users.txt"],
        listen=["tls/0.0.0.0:7447"] if role != "client" else [],
    )
    arguments.update(overrides)
    with pytest.raises(ValueError, match=field):
        secure_config(role, **arguments)


def test_write_config_is_json_readable_by_owner_only(
    tmp_path: Path, files: dict[str, Path]
) -> None:
    config = _router(files)
    path = write_config(tmp_path / "router.json5", config)
    assert json.loads(path.read_text()) == config
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_write_dictionary_lines_and_mode(tmp_path: Path) -> None:
    path = write_dictionary(tmp_path / "users.txt", {"uav1": "p 1", "uav2": "p:2"})
    assert path.read_text() == "uav1:p 1\nuav2:p:2\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    path.chmod(0o644)  # an existing file is tightened too
    write_dictionary(path, {"gcs": "x"})
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


@pytest.mark.parametrize("users", [{}, {"": "p"}, {"a:b": "p"}, {"a": ""}, {"a": "x\ny"}])
def test_write_dictionary_rejects_bad_users(tmp_path: Path, users: dict[str, str]) -> None:
    with pytest.raises(ValueError):
        write_dictionary(tmp_path / "users.txt", users)


# -------------------------------------------------------------------------- resolve


def test_resolve_reads_endpoints_and_security_from_the_file(
    tmp_path: Path, files: dict[str, Path]
) -> None:
    path = write_config(tmp_path / "router.json5", _router(files))
    plan = resolve(config_file=str(path))
    assert plan.listen == ("tls/0.0.0.0:7447",)
    assert plan.security == "tls, mtls, usrpwd"
    assert plan.options.mode == "router"
    # --listen replaces the file's endpoints.
    plan = resolve(listen=["tls/127.0.0.1:9000", "tcp/127.0.0.1:9001"], config_file=str(path))
    assert plan.listen == ("tls/127.0.0.1:9000", "tcp/127.0.0.1:9001")


def test_resolve_without_anything_uses_zenohs_router_default() -> None:
    plan = resolve()
    assert plan.listen == ("tcp/[::]:7447",)
    assert plan.security == "none"


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda c, f: c["transport"]["auth"]["usrpwd"].update(dictionary_file="/gone"), "/gone"),
        (lambda c, f: c["transport"]["link"]["tls"].update(listen_private_key="/k"), "/k"),
        (lambda c, f: c["transport"]["link"]["tls"].pop("root_ca_certificate"), "root_ca"),
        (lambda c, f: c["transport"]["link"]["tls"].pop("listen_certificate"), "listen_cert"),
        (lambda c, f: c["listen"].update(endpoints=["tls/0.0.0.0"]), "tls/0.0.0.0"),
        (
            lambda c, f: c["transport"]["link"]["tls"].update(root_ca_certificate=str(f)),
            "is a directory",
        ),
    ],
)
def test_resolve_names_what_is_wrong(
    tmp_path: Path, files: dict[str, Path], mutate: Any, needle: str
) -> None:
    config = _router(files)
    mutate(config, tmp_path)
    path = write_config(tmp_path / "router.json5", config)
    with pytest.raises(RouterSetupError, match=needle) as info:
        resolve(config_file=str(path))
    assert "\n" not in str(info.value)


def test_resolve_rejects_unreadable_or_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(RouterSetupError, match="no such file"):
        resolve(config_file=str(tmp_path / "missing.json5"))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(RouterSetupError, match=r"broken\.json5") as info:
        resolve(config_file=str(broken))
    assert "\n" not in str(info.value)


def test_register_adds_the_router_subcommand() -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="hullwatch-gcs")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(
        ["router", "--zenoh-listen", "tcp/0.0.0.0:7447", "--zenoh-listen", "tls/h:1"]
    )
    assert args.listen == ["tcp/0.0.0.0:7447", "tls/h:1"]
    assert args.zenoh_config is None and not args.check_config
    assert args.func.__name__ == "run"


def test_listen_is_a_deprecated_alias_with_one_warning(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="hullwatch-gcs")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(
        ["router", "--listen", "tcp/0.0.0.0:7447", "--listen", "tls/h:1", "--connect", "tcp/r:1"]
    )
    assert args.listen == ["tcp/0.0.0.0:7447", "tls/h:1"] and args.connect == ["tcp/r:1"]
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "hullwatch-gcs router: warning: --listen is deprecated; use --zenoh-listen",
        "hullwatch-gcs router: warning: --connect is deprecated; use --zenoh-connect",
    ]
    parser.parse_args(["router", "--zenoh-listen", "tcp/0.0.0.0:7447"])  # control: no warning
    assert capsys.readouterr().err == ""
