"""Test kit for the real-autopilot tests (tests/sitl/autopilots, marker ``autopilot``).

Finds the builds (``$HULLWATCH_ARDUCOPTER`` / ``$HULLWATCH_PX4`` if set, else the development
copies in ``<repo>/../shared/autopilots/``; product code never names that folder), unpacks the
PX4 archive once into a cache folder, checks that the tests run in a private network namespace
(the binaries open ports on every interface and PX4 may broadcast), and gives the tests a small
pymavlink client that waits on conditions with deadlines.

Every ``*_problem`` / ``*_build`` helper returns either what was asked for or ONE line saying why
the tests must skip.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import contextlib
import shutil
import tarfile
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from gcs.autopilots import (
    ENV_VARS,
    AutopilotBuild,
    AutopilotError,
    px4_lock_files,
    px4_lock_held,
    resolve_autopilot,
)

REPO = Path(__file__).resolve().parents[1]

#: The stacks as test parameters, each in its own pytest-xdist group: ``make test`` runs the
#: ArduCopter tests on one worker beside the PX4 tests on the other (one stack's fleet uses about
#: one core), and never two fleets of one stack at once.
STACKS = tuple(pytest.param(s, marks=pytest.mark.xdist_group(s)) for s in ("arducopter", "px4"))
SHARED_AUTOPILOTS = REPO.parent / "shared" / "autopilots"
ARDUCOPTER_BINARY = SHARED_AUTOPILOTS / "arducopter" / "arducopter"
ARDUCOPTER_DEFAULTS = SHARED_AUTOPILOTS / "arducopter" / "copter.parm"
PX4_VERSION = "v1.15.4"
PX4_ARCHIVE = SHARED_AUTOPILOTS / "px4" / f"px4-sitl-{PX4_VERSION}.tar.gz"

NETNS_REASON = (
    "run inside a private network namespace: make test-autopilots (needs root for unshare --net)"
)

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_CMD_REQUEST_MESSAGE = 512
_HOME_POSITION_ID = 242
_IFF_UP = 0x1


# ---------------------------------------------------------------------------------------------
# Where the tests may run


def network_namespace_problem(
    dev: Path = Path("/proc/net/dev"), sys_net: Path = Path("/sys/class/net")
) -> str | None:
    """None in a private network namespace (only ``lo``, and it is up); else why not."""
    try:
        rows = dev.read_text().splitlines()[2:]
    except OSError as exc:
        return f"cannot read {dev} ({exc.strerror}): {NETNS_REASON}"
    names = sorted(row.split(":", 1)[0].strip() for row in rows if ":" in row)
    if names != ["lo"]:
        return NETNS_REASON
    try:
        flags = int((sys_net / "lo" / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return None  # no sysfs: assume the caller brought it up
    if not flags & _IFF_UP:
        return (
            "loopback is down in this network namespace: ip link set lo up (make test-autopilots)"
        )
    return None


def px4_lock_problem(instances: int) -> str | None:
    """A reason to skip when another PX4 on this machine holds one of the instance numbers the
    tests use (PX4's locks live in the machine's /tmp unless the tests have their own)."""
    for index in range(instances):
        lock, _sock = px4_lock_files(index)
        if px4_lock_held(lock):
            return (f"another PX4 on this machine holds {lock}: run with a private /tmp "
                    "(make test-autopilots mounts one)")  # fmt: skip
    return None


# ---------------------------------------------------------------------------------------------
# Builds


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/hullwatch`` (default ``~/.cache/hullwatch``)."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "hullwatch"


def extract_px4(archive: Path = PX4_ARCHIVE, cache: Path | None = None) -> Path:
    """The PX4 root (``…/px4-sitl``, holding ``bin/px4`` and ``etc``) unpacked from ``archive``
    once into ``<cache>/px4-sitl-<version>/``: into a temporary folder next to it, then renamed,
    so a concurrent or interrupted run never sees half an extraction. Symlinks are kept."""
    target = (cache or cache_dir()) / archive.name.removesuffix(".tar.gz")
    root = target / "px4-sitl"
    if (root / "bin" / "px4").is_file():
        return root
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        with tarfile.open(archive) as tar:
            tar.extractall(tmp, filter="tar")  # keeps links and modes, refuses paths outside
        if not (tmp / "px4-sitl" / "bin" / "px4").is_file():
            raise RuntimeError(f"{archive} holds no px4-sitl/bin/px4")
        tmp.chmod(0o755)  # mkdtemp's 0700 would stay on the cache folder
        try:
            tmp.rename(target)
        except OSError:
            if not (root / "bin" / "px4").is_file():  # not another run's extraction: a failure
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def arducopter_build() -> AutopilotBuild | str:
    """The ArduCopter build to test, or why there is none."""
    var = ENV_VARS["arducopter"]
    try:
        if os.environ.get(var, "").strip():
            return resolve_autopilot("arducopter")
        if not ARDUCOPTER_BINARY.is_file():
            return f"no ArduCopter SITL: set {var} or provide {ARDUCOPTER_BINARY}"
        return resolve_autopilot("arducopter", ARDUCOPTER_BINARY, ARDUCOPTER_DEFAULTS)
    except AutopilotError as exc:
        return str(exc)


def px4_build() -> AutopilotBuild | str:
    """The PX4 build to test (the shared archive unpacked into the cache), or why there is
    none."""
    var = ENV_VARS["px4"]
    try:
        if os.environ.get(var, "").strip():
            return resolve_autopilot("px4")
        if not PX4_ARCHIVE.is_file():
            return f"no PX4 SITL: set {var} or provide {PX4_ARCHIVE}"
        try:
            root = extract_px4()
        except (OSError, tarfile.TarError, RuntimeError) as exc:
            return f"cannot unpack {PX4_ARCHIVE} into {cache_dir()}: {exc}"
        return resolve_autopilot("px4", root / "bin" / "px4")
    except AutopilotError as exc:
        return str(exc)


# ---------------------------------------------------------------------------------------------
# A MAVLink client for the tests


def wait_for(
    condition: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05
) -> float:
    """Poll ``condition`` until true; the seconds it took. AssertionError after ``timeout_s``."""
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"not within {timeout_s:g} s: {what}")
        time.sleep(poll_s)
    return time.monotonic() - start


@dataclass
class HomeFix:
    lat_deg: float
    lon_deg: float
    alt_m: float


class Link:
    """A ground-station pymavlink link to one vehicle URL, polled with deadlines."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.conn: Any = mavutil.mavlink_connection(
            url, source_system=255, source_component=190, retries=50, robust_parsing=True
        )
        # Held for every send: a pilot thread (test_real_fleet) sends beside the test's thread.
        self.send_lock = threading.Lock()
        self.heartbeats: dict[int, Any] = {}
        self.homes: dict[int, HomeFix] = {}
        self.boot_ms: dict[int, list[tuple[float, int]]] = {}
        self._last_gcs_heartbeat_s = 0.0

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def pump(self, timeout_s: float = 0.1) -> None:
        """Send the GCS heartbeat once a second and read what arrives within ``timeout_s``."""
        now = time.monotonic()
        if now - self._last_gcs_heartbeat_s >= 1.0:
            self._last_gcs_heartbeat_s = now
            with self.send_lock, contextlib.suppress(OSError):
                self.conn.mav.heartbeat_send(_MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID, 0, 0, 0)
        deadline = now + timeout_s
        while True:
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                return
            self._handle(msg)
            if time.monotonic() >= deadline:
                return

    def _handle(self, msg: Any) -> None:
        kind, sysid = msg.get_type(), msg.get_srcSystem()
        if kind == "HEARTBEAT" and msg.autopilot != _MAV_AUTOPILOT_INVALID:
            self.heartbeats[sysid] = msg
        elif kind == "HOME_POSITION":
            self.homes[sysid] = HomeFix(msg.latitude * 1e-7, msg.longitude * 1e-7,
                                        msg.altitude * 1e-3)  # fmt: skip
        elif kind == "SYSTEM_TIME":
            self.boot_ms.setdefault(sysid, []).append((time.monotonic(), int(msg.time_boot_ms)))

    def wait_heartbeat(self, sysid: int, timeout_s: float) -> Any:
        self.heartbeats.pop(sysid, None)
        start = time.monotonic()
        while sysid not in self.heartbeats:
            if time.monotonic() - start > timeout_s:
                raise AssertionError(f"no HEARTBEAT of sysid {sysid} on {self.url} "
                                     f"within {timeout_s:g} s")  # fmt: skip
            self.pump()
        return self.heartbeats[sysid]

    def request_home(self, sysid: int) -> None:
        with contextlib.suppress(OSError):
            self.conn.mav.command_long_send(
                sysid, 1, _MAV_CMD_REQUEST_MESSAGE, 0, _HOME_POSITION_ID, 0, 0, 0, 0, 0, 0
            )

    def request_system_time(self, sysid: int, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL(SYSTEM_TIME) (ArduPilot streams nothing unasked)."""
        with contextlib.suppress(OSError):
            self.conn.mav.command_long_send(
                sysid, 1, 511, 0, 2, 1e6 / rate_hz, 0, 0, 0, 0, 0
            )  # MAV_CMD_SET_MESSAGE_INTERVAL, SYSTEM_TIME (id 2)

    def set_param(self, sysid: int, name: str, value: float, timeout_s: float) -> None:
        """PARAM_SET (REAL32) until the vehicle's PARAM_VALUE echoes ``value``."""
        self._param_exchange(sysid, name, value, timeout_s)

    def get_param(self, sysid: int, name: str, timeout_s: float) -> float:
        """PARAM_REQUEST_READ until its PARAM_VALUE arrives."""
        return self._param_exchange(sysid, name, None, timeout_s)

    def _param_exchange(
        self, sysid: int, name: str, value: float | None, timeout_s: float
    ) -> float:
        start = time.monotonic()
        sent_s = -1.0
        while time.monotonic() - start < timeout_s:
            if time.monotonic() - sent_s >= 1.0:
                sent_s = time.monotonic()
                if value is None:
                    self.conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
                else:
                    self.conn.mav.param_set_send(sysid, 1, name.encode(), float(value), 9)
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            self._handle(msg)
            if msg.get_type() != "PARAM_VALUE" or msg.get_srcSystem() != sysid:
                continue
            got = msg.param_id.decode() if isinstance(msg.param_id, bytes) else msg.param_id
            if got.rstrip("\x00") == name and (
                value is None or abs(msg.param_value - value) < 1e-3
            ):
                return float(msg.param_value)
        raise AssertionError(f"no PARAM_VALUE {name} from sysid {sysid} within {timeout_s:g} s")
