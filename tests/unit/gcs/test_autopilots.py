"""gcs.autopilots: binary resolution, homes, ports, argv / environment / rc builders, the lock
files, and the process handling with a stand-in autopilot (a shell script; no real SITL)."""

from __future__ import annotations

import json
import math
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import gcs.autopilots as ap
from estimator.core.frames import DEFAULT_ORIGIN, GeodeticOrigin, geodetic_to_ned
from gcs.autopilots import (
    AutopilotBuild,
    AutopilotError,
    AutopilotFleet,
    Home,
    arducopter_argv,
    bound_ports,
    clear_stale_px4_lock,
    companion_url,
    fleet_homes,
    gcs_urls,
    instance_environment,
    instance_ports,
    parse_px4_params,
    plan_fleet,
    px4_argv,
    px4_environment,
    px4_lock_files,
    px4_lock_held,
    px4_rc_params,
    resolve_autopilot,
)
from gcs.mavlink_client import parse_url
from vehicle_sim.core.world import HOME_SPACING_M, home_line_ned_m

# --------------------------------------------------------------------------- binaries


def _executable(path: Path, text: str = "#!/bin/sh\nexit 0\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return path


def _arducopter(tmp_path: Path, parm: bool = True) -> Path:
    binary = _executable(tmp_path / "ac" / "arducopter")
    if parm:
        (binary.parent / "copter.parm").write_text("FRAME_CLASS 1\n")
    return binary


def _px4_root(tmp_path: Path, rcs: bool = True) -> Path:
    root = tmp_path / "px4-sitl"
    _executable(root / "bin" / "px4")
    if rcs:
        (root / "etc" / "init.d-posix").mkdir(parents=True)
        (root / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    return root


def _no_path(name: str) -> str | None:
    return None


def test_option_wins_over_variable_and_path(tmp_path: Path) -> None:
    given_binary = _arducopter(tmp_path / "a")
    other = _arducopter(tmp_path / "b")
    build = resolve_autopilot("arducopter", given_binary, environ={"HULLWATCH_ARDUCOPTER":
                              str(other)}, which=lambda n: str(other))  # fmt: skip
    assert build.binary == given_binary.resolve()
    assert build.defaults == given_binary.parent / "copter.parm"
    assert build.stack == "arducopter" and build.romfs is None


def test_variable_then_path(tmp_path: Path) -> None:
    from_env = _arducopter(tmp_path / "env")
    on_path = _arducopter(tmp_path / "path")
    env = {"HULLWATCH_ARDUCOPTER": str(from_env)}
    assert resolve_autopilot("arducopter", environ=env).binary == from_env.resolve()
    found = resolve_autopilot("arducopter", environ={}, which=lambda n: str(on_path))
    assert found.binary == on_path.resolve()


@pytest.mark.parametrize(("stack", "var"), [("arducopter", "HULLWATCH_ARDUCOPTER"),
                                            ("px4", "HULLWATCH_PX4")])  # fmt: skip
def test_no_binary_names_option_and_variable(stack: str, var: str) -> None:
    with pytest.raises(AutopilotError) as info:
        resolve_autopilot(stack, environ={}, which=_no_path)
    text = str(info.value)
    assert "--autopilot-binary PATH" in text and var in text and "\n" not in text


@pytest.mark.parametrize("source", ["option", "variable"])
def test_missing_or_not_executable_binary(tmp_path: Path, source: str) -> None:
    plain = tmp_path / "arducopter"
    plain.write_text("not executable")
    for candidate in (plain, tmp_path / "missing"):
        binary = candidate if source == "option" else None
        env = {} if source == "option" else {"HULLWATCH_ARDUCOPTER": str(candidate)}
        with pytest.raises(AutopilotError) as info:
            resolve_autopilot("arducopter", binary, environ=env, which=_no_path)
        text = str(info.value)
        assert str(candidate) in text
        assert "--autopilot-binary" in text and "HULLWATCH_ARDUCOPTER" in text


def test_arducopter_needs_a_defaults_file(tmp_path: Path) -> None:
    binary = _arducopter(tmp_path, parm=False)
    with pytest.raises(AutopilotError, match="--autopilot-defaults FILE"):
        resolve_autopilot("arducopter", binary, environ={})
    with pytest.raises(AutopilotError, match="no ArduCopter defaults file"):
        resolve_autopilot("arducopter", binary, tmp_path / "nope.parm", environ={})
    mine = tmp_path / "mine.parm"
    mine.write_text("SYSID_MYGCS 255\n")
    assert resolve_autopilot("arducopter", binary, mine, environ={}).defaults == mine
    comma = tmp_path / "a,b.parm"
    comma.write_text("X 1\n")
    with pytest.raises(AutopilotError, match="comma"):
        resolve_autopilot("arducopter", binary, comma, environ={})


def test_arducopter_defaults_next_to_a_symlinked_binary(tmp_path: Path) -> None:
    real = _arducopter(tmp_path / "build")
    link_dir = tmp_path / "bin"
    link_dir.mkdir()
    (link_dir / "arducopter").symlink_to(real)
    build = resolve_autopilot("arducopter", link_dir / "arducopter", environ={})
    assert build.binary == real.resolve() and build.defaults == real.parent / "copter.parm"


def test_px4_root_binary_and_romfs(tmp_path: Path) -> None:
    root = _px4_root(tmp_path)
    for given_path in (root, root / "bin" / "px4"):
        build = resolve_autopilot("px4", given_path, environ={})
        assert build.binary == (root / "bin" / "px4").resolve()
        assert build.romfs == root.resolve() / "etc"
        assert build.defaults is None and build.px4_params == ()
    link = tmp_path / "px4-link"
    link.symlink_to(root / "bin" / "px4")
    assert resolve_autopilot("px4", environ={"HULLWATCH_PX4": str(link)}).romfs == (
        root.resolve() / "etc"
    )


def test_px4_without_romfs(tmp_path: Path) -> None:
    root = _px4_root(tmp_path, rcs=False)
    with pytest.raises(AutopilotError, match=r"no PX4 ROMFS .*--autopilot-binary.*HULLWATCH_PX4"):
        resolve_autopilot("px4", root, environ={})


def test_px4_defaults_file_is_parsed(tmp_path: Path) -> None:
    root = _px4_root(tmp_path)
    params = tmp_path / "extra.params"
    params.write_text("# mine\nCOM_ARM_WO_GPS 1\nMPC_XY_VEL_MAX,8.5\n")
    build = resolve_autopilot("px4", root, params, environ={})
    assert build.defaults == params
    assert build.px4_params == (("COM_ARM_WO_GPS", "1"), ("MPC_XY_VEL_MAX", "8.5"))
    with pytest.raises(AutopilotError, match="cannot read autopilot defaults"):
        resolve_autopilot("px4", root, tmp_path / "missing.params", environ={})


def test_unknown_stack() -> None:
    with pytest.raises(AutopilotError, match="unknown autopilot 'hullwatch'"):
        resolve_autopilot("hullwatch", environ={})


# --------------------------------------------------------------------------- PX4 parameters


def test_px4_params_formats() -> None:
    text = (
        "# QGroundControl\n"
        "1\t1\tMPC_XY_CRUISE\t5.000000000000000000\t9\n"
        "NAV_DLL_ACT 0   # comment\n"
        "\n"
        "COM_DISARM_LAND, -1\n"
        "NAV_DLL_ACT 2\n"
    )
    assert parse_px4_params(text) == (
        ("MPC_XY_CRUISE", "5.000000000000000000"),
        ("NAV_DLL_ACT", "2"),  # the later line wins
        ("COM_DISARM_LAND", "-1"),
    )


@pytest.mark.parametrize(
    ("line", "why"),
    [("lower_case 1", "not a PX4 parameter name"),
     ("A_NAME_THAT_IS_TOO_LONG 1", "not a PX4 parameter name"),
     ("COM_X 1; reboot", "expected 'NAME VALUE'"),
     ("COM_X $(reboot)", "not a finite number"),
     ("COM_X nan", "not a finite number"),
     ("COM_X 1e999", "not a finite number"),
     ("COM_X", "expected 'NAME VALUE'"),
     ("MAV_SYS_ID 7", "set by Hullwatch"),
     ("SIH_LOC_H0 100", "set by Hullwatch")],
)  # fmt: skip
def test_px4_params_errors_name_the_line(line: str, why: str) -> None:
    with pytest.raises(AutopilotError) as info:
        parse_px4_params(f"COM_OK 1\n{line}\n", "f.params")
    assert "f.params line 2" in str(info.value) and why in str(info.value)


def test_px4_rc_params() -> None:
    home = Home(-35.0, 149.0, 584.25)
    text = px4_rc_params(3, home, extra=[("COM_ARM_WO_GPS", "1")])
    lines = text.splitlines()
    assert lines[0] == "#!/bin/sh" and "instance 3" in lines[1]
    assert lines[-2:] == ["param set COM_ARM_WO_GPS 1", "param set SIH_LOC_H0 584.250"]
    assert "COM_DL_LOSS_T" not in text
    fast = px4_rc_params(0, home, speedup=4.0)
    assert "param set COM_DL_LOSS_T 40" in fast and "param set COM_RC_LOSS_T 2" in fast
    assert fast.splitlines()[-1] == "param set SIH_LOC_H0 584.250"
    with pytest.raises(ValueError):
        px4_rc_params(0, home, extra=[("X", "1; rm -rf /")])


# --------------------------------------------------------------------------- homes


def test_homes_are_the_simulators() -> None:
    homes = fleet_homes(DEFAULT_ORIGIN, 3)
    expected = home_line_ned_m(None, DEFAULT_ORIGIN, 3)
    for home, ned in zip(homes, expected, strict=True):
        got = geodetic_to_ned(home.lat_deg, home.lon_deg, home.alt_m, DEFAULT_ORIGIN)
        np.testing.assert_allclose(got, ned, atol=1e-6)
    assert homes[0] == Home(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)


def test_home_with_a_first_position() -> None:
    homes = fleet_homes(DEFAULT_ORIGIN, 2, first=(-35.0, 149.0, 600.0))
    assert homes[0].lat_deg == pytest.approx(-35.0) and homes[0].alt_m == pytest.approx(600.0)
    assert homes[1].alt_m == pytest.approx(600.0)


def test_home_encodings() -> None:
    home = Home(-35.36326249, 149.16523751, 584.0, 90.0)
    assert home.lat_e7 == -353632625 and home.lon_e7 == 1491652375
    lat, lon, alt, yaw = (float(x) for x in home.arducopter_text().split(","))
    assert (lat, lon, alt, yaw) == pytest.approx((-35.36326249, 149.16523751, 584.0, 90.0))
    with pytest.raises(ValueError):
        fleet_homes(DEFAULT_ORIGIN, 0)


_origins = st.builds(
    GeodeticOrigin,
    lat_deg=st.floats(-80.0, 80.0),
    lon_deg=st.floats(-180.0, 180.0),
    alt_m=st.floats(-400.0, 8000.0),
)


@given(origin=_origins, vehicles=st.integers(1, 40))
def test_homes_property(origin: GeodeticOrigin, vehicles: int) -> None:
    homes = fleet_homes(origin, vehicles)
    assert len({(h.lat_e7, h.lon_e7) for h in homes}) == vehicles  # distinct at 1e-7°
    for i, home in enumerate(homes):
        ned = geodetic_to_ned(home.lat_deg, home.lon_deg, home.alt_m, origin)
        assert math.hypot(ned[0], ned[1]) <= HOME_SPACING_M * i + 1e-3
        assert abs(ned[1] - HOME_SPACING_M * i) < 1e-3 and abs(ned[2]) < 1e-6
        # the integers PX4 gets are the home within 2 cm (1e-7° ≈ 1.1 cm)
        e7 = geodetic_to_ned(home.lat_e7 * 1e-7, home.lon_e7 * 1e-7, home.alt_m, origin)
        assert math.hypot(e7[0] - ned[0], e7[1] - ned[1]) < 0.02


# --------------------------------------------------------------------------- ports and URLs


@given(stack=st.sampled_from(["arducopter", "px4"]), data=st.data())
def test_ports_property(stack: ap.Stack, data: st.DataObject) -> None:
    n = data.draw(st.integers(1, ap.MAX_VEHICLES[stack]))
    urls = [companion_url(stack, i) for i in range(n)]
    gcs = gcs_urls(stack, n)
    assert len(set(urls)) == n
    assert len(set(gcs)) == len(gcs) == (n if stack == "arducopter" else 1)
    listen = {parse_url(u).port for u in [*urls, *gcs]}
    bound = [p for i in range(n) for p in instance_ports(stack, i)]
    assert len({(p.port, p.proto) for p in bound}) == len(bound)  # no instance clashes
    assert all(1024 < p.port < 65536 for p in bound)
    if stack == "arducopter":  # the URLs are the vehicles' own TCP servers
        assert {p.port for p in bound} >= listen
        assert all(parse_url(u).kind == "tcp" for u in [*urls, *gcs])
    else:  # the companions and the GCS listen where no instance binds
        assert not listen & {p.port for p in bound}
        assert all(parse_url(u).kind == "udpin" for u in [*urls, *gcs])


def test_known_ports() -> None:
    assert companion_url("arducopter", 2) == "tcp:127.0.0.1:5780"
    assert gcs_urls("arducopter", 2) == ("tcp:127.0.0.1:5762", "tcp:127.0.0.1:5772")
    assert [p.port for p in instance_ports("arducopter", 1)] == [5770, 5772, 5773, 5511]
    assert companion_url("px4", 3) == "udpin:127.0.0.1:14543"
    assert gcs_urls("px4", 5) == ("udpin:127.0.0.1:14550",)
    assert instance_ports("px4", 3)[0] == ap.BoundPort(14583, "udp", "PX4 API link of 4")
    with pytest.raises(ValueError):
        companion_url("px4", 10)  # PX4 shares 14549 from instance 10 on


# --------------------------------------------------------------------------- argv, environment


def test_arducopter_argv() -> None:
    home = Home(-35.5, 149.25, 584.0)
    argv = arducopter_argv(Path("/b/arducopter"), Path("/b/copter.parm"), 2, home,
                           speedup=2.5, wipe=True)  # fmt: skip
    assert argv == ("/b/arducopter", "--model", "+", "--speedup", "2.5", "--defaults",
                    "/b/copter.parm", "-I", "2", "--sysid", "3", "--home",
                    "-35.500000000,149.250000000,584.000,0", "-w")  # fmt: skip
    assert "-w" not in arducopter_argv(Path("a"), Path("p"), 0, home, wipe=False)
    with pytest.raises(ValueError, match="speedup"):
        arducopter_argv(Path("a"), Path("p"), 0, home, speedup=0.0, wipe=False)


def test_px4_argv_and_environment() -> None:
    assert px4_argv(Path("/r/bin/px4"), Path("/r/etc"), 4, Path("/run/autopilot-5")) == (
        "/r/bin/px4", "-i", "4", "-d", "-w", "/run/autopilot-5", "/r/etc"
    )  # fmt: skip
    env = px4_environment(Home(-35.3632625, 149.1652375, 584.0))
    assert env == {
        "PX4_SYS_AUTOSTART": "10040",
        "PX4_SIMULATOR": "sihsim",
        "PX4_SIM_MODEL": "sihsim_quadx",
        "PX4_HOME_LAT": "-353632625",  # integers: a decimal value is truncated by SIH
        "PX4_HOME_LON": "1491652375",
    }
    assert px4_environment(Home(0, 0, 0), speedup=3.0)["PX4_SIM_SPEED_FACTOR"] == "3.0"


def _build(stack: ap.Stack, tmp_path: Path, binary: Path | None = None) -> AutopilotBuild:
    if stack == "arducopter":
        return AutopilotBuild(stack=stack, binary=binary or tmp_path / "arducopter",
                              defaults=tmp_path / "copter.parm")  # fmt: skip
    extra = (("COM_ARM_WO_GPS", "1"),)
    return AutopilotBuild(stack=stack, binary=binary or tmp_path / "bin" / "px4",
                          romfs=tmp_path / "etc", px4_params=extra)  # fmt: skip


def test_plan_px4(tmp_path: Path) -> None:
    plan = plan_fleet(_build("px4", tmp_path), 2, tmp_path / "run", DEFAULT_ORIGIN, speedup=2.0)
    one = plan.instances[1]
    assert (one.index, one.sysid) == (1, 2)
    assert one.workdir == tmp_path / "run" / "autopilot-2"
    assert one.log == tmp_path / "run" / "autopilot-2.log"
    assert one.companion_url == "udpin:127.0.0.1:14541"
    assert one.gcs_url == "udpin:127.0.0.1:14550" and plan.gcs_urls == (one.gcs_url,)
    assert dict(one.env)["PX4_SIM_SPEED_FACTOR"] == "2.0"
    name, rc = one.files[0]
    assert name == "hullwatch-rc/px4-rc.params" and one.path_prefix == one.workdir / "hullwatch-rc"
    assert "param set COM_ARM_WO_GPS 1" in rc and f"SIH_LOC_H0 {DEFAULT_ORIGIN.alt_m:.3f}" in rc
    env = instance_environment(one, {"PATH": "/usr/bin", "PX4_SIM_SPEED_FACTOR": "9",
                                     "PX4_GZ_WORLD": "x", "HOME": "/root"})  # fmt: skip
    assert env["PATH"] == f"{one.workdir / 'hullwatch-rc'}{os.pathsep}/usr/bin"
    assert env["PX4_SIM_SPEED_FACTOR"] == "2.0" and "PX4_GZ_WORLD" not in env
    assert env["HOME"] == "/root"
    json.dumps(plan.manifest())
    assert plan.summary().startswith("2 × PX4 SITL")


def test_plan_arducopter(tmp_path: Path) -> None:
    plan = plan_fleet(_build("arducopter", tmp_path), 3, tmp_path / "run", DEFAULT_ORIGIN)
    assert plan.companion_urls == ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5770",
                                   "tcp:127.0.0.1:5780")  # fmt: skip
    last = plan.instances[2]
    assert last.command(wipe=True)[-1] == "-w" and "-w" not in last.command(wipe=False)
    assert last.argv[last.argv.index("--sysid") + 1] == "3" and last.env == ()
    assert instance_environment(last, {"PX4_HOME_LAT": "1"}) == {"PX4_HOME_LAT": "1"}
    assert plan.manifest()["instances"][2]["companion_url"] == "tcp:127.0.0.1:5780"


@pytest.mark.parametrize(("stack", "n"), [("px4", 11), ("px4", 0), ("arducopter", 255)])
def test_plan_refuses_fleet_sizes(tmp_path: Path, stack: ap.Stack, n: int) -> None:
    with pytest.raises(AutopilotError, match="fleets have 1 to"):
        plan_fleet(_build(stack, tmp_path), n, tmp_path, DEFAULT_ORIGIN)


def test_plan_refuses_a_px4_folder_that_would_split_path(tmp_path: Path) -> None:
    with pytest.raises(AutopilotError, match="contains ':'"):
        plan_fleet(_build("px4", tmp_path), 1, tmp_path / "a:b", DEFAULT_ORIGIN)
    plan_fleet(_build("arducopter", tmp_path), 1, tmp_path / "a:b", DEFAULT_ORIGIN)


def test_plan_refuses_speedups(tmp_path: Path) -> None:
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(AutopilotError, match="speedup"):
            plan_fleet(_build("px4", tmp_path), 1, tmp_path, DEFAULT_ORIGIN, speedup=bad)


# --------------------------------------------------------------------------- /proc/net, locks

_PROC_TCP = """\
  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 00000000:1680 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 1 1
   1: 0100007F:C350 0100007F:1680 01 00000000:00000000 00:00000000 00000000     0        0 2 1
"""
_PROC_UDP = """\
   sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
  7: 00000000:38F4 0100007F:38CE 01 00000000:00000000 00:00000000 00000000     0        0 3 2
  8: 00000000:4862 00000000:0000 07 00000000:00000000 00:00000000 00000000     0        0 4 2
"""


def test_bound_ports() -> None:
    assert bound_ports(_PROC_TCP, listening=True) == {5760}
    assert bound_ports(_PROC_TCP, listening=False) == {5760, 50000}
    assert bound_ports(_PROC_UDP, listening=False) == {14580, 18530}
    assert bound_ports("header only\n", listening=False) == set()


def _hold_lock(path: Path) -> subprocess.Popen[str]:
    code = ("import fcntl, os, sys, time\n"
            "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)\n"
            "fcntl.lockf(fd, fcntl.LOCK_EX)\n"
            "print('held', flush=True)\n"
            "time.sleep(60)\n")  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
    return holder


def test_px4_locks(tmp_path: Path) -> None:
    lock, sock = px4_lock_files(3, tmp_path)
    assert (lock.name, sock.name) == ("px4_lock-3", "px4-sock-3")
    assert px4_lock_files(0) == (Path("/tmp/px4_lock-0"), Path("/tmp/px4-sock-0"))
    assert not px4_lock_held(lock) and clear_stale_px4_lock(3, tmp_path)  # nothing there
    lock.write_text("")
    sock.write_text("")
    assert clear_stale_px4_lock(3, tmp_path)  # stale: nobody holds the lock
    assert not lock.exists() and not sock.exists()
    sock.write_text("")
    holder = _hold_lock(lock)
    try:
        assert px4_lock_held(lock)
        assert not clear_stale_px4_lock(3, tmp_path)
        assert lock.exists() and sock.exists()  # a live PX4's files stay
    finally:
        holder.kill()
        holder.wait()
    assert clear_stale_px4_lock(3, tmp_path) and not lock.exists()


# --------------------------------------------------------------------------- processes

_FAKE = """#!/bin/sh
echo "fake autopilot $*"
if [ -n "$FAKE_IGNORE_TERM" ]; then trap '' TERM; fi
if [ -n "$FAKE_EXIT" ]; then echo "cannot open port"; exit 3; fi
sleep 60 &
echo $! > child.pid
wait
"""


@pytest.fixture
def fake_fleet(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[ap.FleetPlan, Path]:
    monkeypatch.setattr(ap, "first_port_conflict", lambda ports: None)  # not the host's ports
    binary = _executable(tmp_path / "fake" / "px4", _FAKE)
    build = _build("px4", tmp_path, binary)
    locks = tmp_path / "locks"
    locks.mkdir()
    return plan_fleet(build, 2, tmp_path / "run", DEFAULT_ORIGIN), locks


def _child_pid(plan: ap.FleetPlan, index: int) -> int:
    path = plan.instances[index].workdir / "child.pid"
    from_file: list[int] = []

    def read() -> bool:
        with_text = path.read_text().strip() if path.exists() else ""
        if with_text:
            from_file.append(int(with_text))
        return bool(with_text)

    deadline = time.monotonic() + 10.0
    while not read():
        assert time.monotonic() < deadline, "the fake never started its child"
        time.sleep(0.02)
    return from_file[0]


def _gone(pid: int) -> bool:
    """No such process, or a zombie waiting for its (new) parent to reap it."""
    try:
        stat_line = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat_line.rsplit(")", 1)[1].split()[0] == "Z"


def _wait_gone(pid: int) -> bool:
    deadline = time.monotonic() + 5.0  # the orphan is reaped by init
    while not _gone(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_fleet_start_kill_restart_stop(fake_fleet: tuple[ap.FleetPlan, Path]) -> None:
    plan, locks = fake_fleet
    stale = px4_lock_files(1, locks)
    for path in stale:
        path.write_text("")
    with AutopilotFleet(plan, lock_dir=locks) as fleet:
        fleet.start()
        assert not any(p.exists() for p in stale)  # stale lock files cleared before the start
        assert fleet.alive(0) and fleet.alive(1)
        children = [_child_pid(plan, i) for i in range(2)]
        rc = (plan.instances[1].workdir / "hullwatch-rc" / "px4-rc.params").read_text()
        assert "SIH_LOC_H0" in rc
        first_pid = fleet.pid(1)
        fleet.kill(1)
        assert not fleet.alive(1) and fleet.alive(0) and fleet.pid(1) is None
        assert _wait_gone(children[1]), "the instance's child outlived it"
        (plan.instances[1].workdir / "child.pid").unlink()
        fleet.restart(1)
        assert fleet.alive(1) and fleet.pid(1) != first_pid
        children[1] = _child_pid(plan, 1)
        log = plan.instances[1].log.read_text()
        assert log.count("fake autopilot -i 1 -d -w") == 2  # appended on restart
        codes = fleet.stop_all()
        assert set(codes) == {0, 1}
        assert not fleet.alive(0) and not fleet.alive(1)
    assert all(_wait_gone(pid) for pid in children)


def test_stop_all_kills_what_ignores_sigterm(
    fake_fleet: tuple[ap.FleetPlan, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    plan, locks = fake_fleet
    monkeypatch.setenv("FAKE_IGNORE_TERM", "1")
    fleet = AutopilotFleet(plan, lock_dir=locks)
    fleet.start()
    children = [_child_pid(plan, i) for i in range(2)]
    start = time.monotonic()
    codes = fleet.stop_all(wait_s=0.3)
    assert time.monotonic() - start < 5.0
    assert codes == {0: None, 1: None}  # both had to be killed
    assert all(_wait_gone(pid) for pid in children)


def test_wait_ready_reports_a_death(
    fake_fleet: tuple[ap.FleetPlan, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    plan, locks = fake_fleet
    monkeypatch.setenv("FAKE_EXIT", "1")
    with AutopilotFleet(plan, lock_dir=locks) as fleet:
        fleet.start()
        with pytest.raises(AutopilotError, match=r"PX4 SITL 1 exited \(code 3\): cannot open port"):
            fleet.wait_ready(10.0)


def test_wait_ready_timeout(
    fake_fleet: tuple[ap.FleetPlan, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    plan, locks = fake_fleet
    monkeypatch.setattr(ap, "_proc_ports", lambda proto, listening: set())
    with AutopilotFleet(plan, lock_dir=locks) as fleet:
        fleet.start()
        with pytest.raises(AutopilotError, match=r"did not open udp port 14580 within 0\.2 s"):
            fleet.wait_ready(0.2)


def test_a_held_px4_lock_stops_the_start(fake_fleet: tuple[ap.FleetPlan, Path]) -> None:
    plan, locks = fake_fleet
    holder = _hold_lock(px4_lock_files(1, locks)[0])
    try:
        fleet = AutopilotFleet(plan, lock_dir=locks)
        with pytest.raises(AutopilotError, match="PX4 instance 1 already runs on this machine"):
            fleet.start()
        assert not fleet.alive(0)  # what had started is stopped again
        with pytest.raises(AutopilotError, match="already started"):
            fleet.start()
    finally:
        holder.kill()
        holder.wait()


def test_kill_with_a_signal(fake_fleet: tuple[ap.FleetPlan, Path]) -> None:
    plan, locks = fake_fleet
    with AutopilotFleet(plan, lock_dir=locks) as fleet:
        fleet.start()
        child = _child_pid(plan, 0)
        assert fleet.kill(0, sig=signal.SIGKILL) == -signal.SIGKILL
        assert not fleet.alive(0) and _wait_gone(child)
        assert fleet.kill(0) is None  # not running
        with pytest.raises(IndexError):
            fleet.alive(2)
