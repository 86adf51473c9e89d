"""Fleets of real autopilots in software-in-the-loop: ArduCopter SITL and PX4 SIH.

What ``hullwatch-gcs up --autopilot arducopter|px4`` starts instead of the Hullwatch simulator:
N instances of a user-supplied build, numbered the way ``sim_vehicle.py --count N --auto-sysid``
and PX4's ``Tools/simulation/sitl_multiple_run.sh`` number them (instance ``i``, sysid
``i + 1``), each in its own working directory of the run folder.

ArduCopter SITL:

- binary: ``--autopilot-binary PATH``, else ``$HULLWATCH_ARDUCOPTER``, else ``arducopter`` on PATH;
- defaults: the ``--defaults`` parm file (``--autopilot-defaults FILE``, else ``copter.parm``
  next to the binary; one is required);
- instance i: ``-I i --sysid i+1 --home lat,lon,alt_amsl,yaw --speedup S``;
- companion link ``tcp:127.0.0.1:5760+10i`` (SERIAL0: the vehicle waits for its first client),
  GCS link ``tcp:127.0.0.1:5762+10i`` per vehicle (SERIAL1; SERIAL2 is 5763+10i).

PX4 SITL with its SIH simulator (airframe 10040, ``sihsim_quadx``):

- binary: ``<root>/bin/px4`` (or ``<root>``) from the option, ``$HULLWATCH_PX4`` or ``px4`` on
  PATH; its ROMFS is ``<root>/etc``;
- defaults: an optional parameter file (:func:`parse_px4_params`), applied at every start after
  the airframe's defaults;
- instance i: ``-i i`` (PX4's rcS sets MAV_SYS_ID = i + 1); home ``PX4_HOME_LAT`` /
  ``PX4_HOME_LON`` as integers in 1e-7 degrees (SIH truncates a decimal value to ~0°), the home
  altitude SIH_LOC_H0 (m AMSL; no variable for it in v1.15) set by a ``px4-rc.params`` that the
  rcS sources from PATH; speedup ``PX4_SIM_SPEED_FACTOR=S`` (SIH's lockstep loop honours it; the
  link-loss timeouts are scaled as the rcS does, here without ``bc``);
- companion link ``udpin:127.0.0.1:14540+i`` (the API link, sent from UDP 14580+i), GCS link
  ``udpin:127.0.0.1:14550`` shared by all instances (sent from 18570+i).

Homes lie on the Hullwatch simulator's line (``vehicle_sim.core.world.home_line_ned_m``: vehicle
i is ``HOME_SPACING_M · i`` east of the scenario origin, on the ground at the origin altitude).

Run folder layout: ``<run>/autopilot-<sysid>/`` is instance i's working directory (ArduCopter:
``eeprom.bin``, ``logs/``, ``terrain/``; PX4: ``parameters.bson``, ``dataman``, ``log/``, the
``etc`` link and ``hullwatch-rc/px4-rc.params``) and ``<run>/autopilot-<sysid>.log`` its stdout and
stderr (appended to on a restart).

PX4 keeps ``/tmp/px4_lock-i`` (a POSIX record lock held while instance i runs) and the server
socket ``/tmp/px4-sock-i`` for the whole machine. Before instance i starts, stale ones (lock not
held) are removed; a held lock means another PX4 with that instance number runs on this machine
and is an error. Both are removed after the instance stops.

Pure parts (no processes, no files): :func:`resolve_autopilot`'s checks aside, the homes
(:func:`fleet_homes`), argv / environment / rc-script builders, URLs and ports
(:func:`plan_fleet`, :class:`FleetPlan`, :class:`InstancePlan`) and :func:`bound_ports` (a
``/proc/net`` table reader). :class:`AutopilotFleet` runs a plan: start, readiness (the instance's
MAVLink port bound, read from ``/proc/net``; no MAVLink traffic), kill / restart one instance,
stop all (SIGTERM to each instance's process group, a bounded wait, SIGKILL).

No pymavlink here: the MAVLink side of these vehicles is :mod:`gcs.mavlink_client`'s.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

from estimator.core.frames import GeodeticOrigin, ned_to_geodetic
from vehicle_sim.core.world import home_line_ned_m

__all__ = [
    "ARDUCOPTER_GCS_BASE_PORT",
    "ARDUCOPTER_SERIAL0_BASE_PORT",
    "ARDUCOPTER_SERIAL2_BASE_PORT",
    "ARDUCOPTER_STRIDE",
    "AUTOPILOT_CHOICES",
    "BINARY_OPTION",
    "DEFAULTS_OPTION",
    "ENV_VARS",
    "MAX_VEHICLES",
    "PX4_AIRFRAME",
    "PX4_API_LOCAL_BASE_PORT",
    "PX4_API_REMOTE_BASE_PORT",
    "PX4_GCS_LOCAL_BASE_PORT",
    "PX4_GCS_PORT",
    "PX4_LOCK_DIR",
    "PX4_RESERVED_PARAMS",
    "AutopilotBuild",
    "AutopilotError",
    "AutopilotFleet",
    "BoundPort",
    "FleetPlan",
    "Home",
    "InstancePlan",
    "Stack",
    "arducopter_argv",
    "bound_ports",
    "clear_stale_px4_lock",
    "companion_url",
    "first_port_conflict",
    "fleet_homes",
    "gcs_urls",
    "instance_environment",
    "instance_ports",
    "parse_px4_params",
    "plan_fleet",
    "px4_argv",
    "px4_environment",
    "px4_lock_files",
    "px4_lock_held",
    "px4_rc_params",
    "resolve_autopilot",
]

Stack = Literal["arducopter", "px4"]
#: ``up --autopilot`` values: the Hullwatch simulator or one of the real stacks here.
AUTOPILOT_CHOICES: Final = ("hullwatch", "arducopter", "px4")

BINARY_OPTION: Final = "--autopilot-binary"
DEFAULTS_OPTION: Final = "--autopilot-defaults"
ENV_VARS: Final[Mapping[Stack, str]] = {
    "arducopter": "HULLWATCH_ARDUCOPTER",
    "px4": "HULLWATCH_PX4",
}
_PATH_NAMES: Final[Mapping[Stack, str]] = {"arducopter": "arducopter", "px4": "px4"}
_LABELS: Final[Mapping[Stack, str]] = {"arducopter": "ArduCopter SITL", "px4": "PX4 SITL"}

ARDUCOPTER_SERIAL0_BASE_PORT: Final = 5760  # TCP, the companion link (first client awaited)
ARDUCOPTER_GCS_BASE_PORT: Final = 5762  # TCP SERIAL1, the ground station's link
ARDUCOPTER_SERIAL2_BASE_PORT: Final = 5763  # TCP SERIAL2
_ARDUCOPTER_SIM_IN_BASE_PORT: Final = 5501  # UDP, its physics input
ARDUCOPTER_STRIDE: Final = 10  # -I i adds 10 i to every port
ARDUCOPTER_DEFAULTS_NAME: Final = "copter.parm"

PX4_API_REMOTE_BASE_PORT: Final = 14540  # the companion listens on 14540 + i
PX4_API_LOCAL_BASE_PORT: Final = 14580  # PX4 sends from 14580 + i
PX4_GCS_PORT: Final = 14550  # every instance's GCS link sends here
PX4_GCS_LOCAL_BASE_PORT: Final = 18570  # … from 18570 + i
_PX4_PAYLOAD_LOCAL_BASE_PORT: Final = 14280
_PX4_GIMBAL_LOCAL_BASE_PORT: Final = 13030
_PX4_SIH_DISPLAY_LOCAL_BASE_PORT: Final = 19450
PX4_AIRFRAME: Final = 10040  # sihsim_quadx
_PX4_MODEL: Final = "sihsim_quadx"
PX4_LOCK_DIR: Final = Path("/tmp")  # fixed in PX4's posix main, not TMPDIR
_PX4_RC_DIR: Final = "hullwatch-rc"
#: Parameters Hullwatch sets itself (sysid, home): a defaults file must not.
PX4_RESERVED_PARAMS: Final = frozenset({"MAV_SYS_ID", "SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0"})

#: Vehicles per stack: sysid 255 is the ground station's; PX4's rcS gives instances ≥ 10 one
#: shared API port (14549), so each vehicle's companion link needs i ≤ 9.
MAX_VEHICLES: Final[Mapping[Stack, int]] = {"arducopter": 254, "px4": 10}

STOP_WAIT_S: Final = 10.0
_KILL_WAIT_S: Final = 5.0
_POLL_S: Final = 0.02


class AutopilotError(RuntimeError):
    """A build that cannot be used, or an instance that cannot start or died: one line."""


# ---------------------------------------------------------------------------------------------
# Binaries


@dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotBuild:
    """A checked autopilot build.

    ``binary`` is the executable (symlinks resolved); ``romfs`` PX4's ``<root>/etc``;
    ``defaults`` the ArduCopter ``--defaults`` file or PX4's extra parameter file (None: none),
    whose parsed ``(name, value)`` pairs are ``px4_params``.
    """

    stack: Stack
    binary: Path
    romfs: Path | None = None
    defaults: Path | None = None
    px4_params: tuple[tuple[str, str], ...] = ()

    @property
    def label(self) -> str:
        return _LABELS[self.stack]


def _check_stack(stack: str) -> Stack:
    if stack not in ENV_VARS:
        raise AutopilotError(f"unknown autopilot {stack!r}; choose arducopter or px4")
    return stack  # type: ignore[return-value]


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def resolve_autopilot(
    stack: str,
    binary: str | os.PathLike[str] | None = None,
    defaults: str | os.PathLike[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
    which: Callable[[str], str | None] = shutil.which,
) -> AutopilotBuild:
    """Find and check the build: ``binary`` (the option), else ``$HULLWATCH_ARDUCOPTER`` /
    ``$HULLWATCH_PX4``, else ``arducopter`` / ``px4`` on PATH.

    PX4: ``binary`` may also be the root folder; the ROMFS is ``<root>/etc`` of
    ``<root>/bin/px4``. ``defaults``: ArduCopter's parm file (default: ``copter.parm`` next to
    the binary; one is required), PX4's optional extra parameter file.

    Raises
    ------
    AutopilotError
        One line naming what is missing and the option / variable that supplies it.
    """
    kind = _check_stack(stack)
    env = os.environ if environ is None else environ
    var, label, name = ENV_VARS[kind], _LABELS[kind], _PATH_NAMES[kind]
    fix = f"give {BINARY_OPTION} PATH or set {var}"
    if binary is not None and str(binary).strip():
        candidate, source = Path(binary).expanduser(), BINARY_OPTION
    elif env.get(var, "").strip():
        candidate, source = Path(env[var].strip()).expanduser(), var
    else:
        found = which(name)
        if found is None:
            raise AutopilotError(f"no {label} binary: {fix} (or put {name} on PATH)")
        candidate, source = Path(found), f"{name} on PATH"
    if kind == "px4" and candidate.is_dir():
        candidate = candidate / "bin" / "px4"
    if not candidate.exists():
        raise AutopilotError(f"no {label} binary at {candidate} (from {source}): {fix}")
    if not _is_executable(candidate):
        raise AutopilotError(f"{label} binary {candidate} (from {source}) is not an executable "
                             f"file: {fix}")  # fmt: skip
    resolved = candidate.resolve()
    if kind == "arducopter":
        return AutopilotBuild(
            stack=kind, binary=resolved, defaults=_arducopter_defaults(defaults, candidate)
        )
    root = resolved.parent.parent
    romfs = root / "etc"
    if not (romfs / "init.d-posix" / "rcS").is_file():
        raise AutopilotError(
            f"no PX4 ROMFS at {romfs} (a PX4 SITL build has <root>/bin/px4 next to "
            f"<root>/etc/init.d-posix/rcS): {fix}"
        )
    if defaults is None or not str(defaults).strip():
        return AutopilotBuild(stack=kind, binary=resolved, romfs=romfs)
    path = Path(defaults).expanduser().absolute()
    params = parse_px4_params(_read_text(path), str(path))
    return AutopilotBuild(stack=kind, binary=resolved, romfs=romfs, defaults=path,
                          px4_params=params)  # fmt: skip


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise AutopilotError(f"autopilot defaults {path} ({DEFAULTS_OPTION}) is not text") from None
    except OSError as exc:
        raise AutopilotError(f"cannot read autopilot defaults {path} ({DEFAULTS_OPTION}): "
                             f"{exc.strerror or exc}") from None  # fmt: skip


def _arducopter_defaults(defaults: str | os.PathLike[str] | None, binary: Path) -> Path:
    if defaults is not None and str(defaults).strip():
        path = Path(defaults).expanduser().absolute()
        if not path.is_file():
            raise AutopilotError(f"no ArduCopter defaults file {path} ({DEFAULTS_OPTION} FILE)")
        _read_text(path)  # readable
    else:
        nearby = [binary.absolute().parent / ARDUCOPTER_DEFAULTS_NAME,
                  binary.resolve().parent / ARDUCOPTER_DEFAULTS_NAME]  # fmt: skip
        path = next((p for p in nearby if p.is_file()), nearby[0])
        if not path.is_file():
            raise AutopilotError(f"no ArduCopter defaults file: give {DEFAULTS_OPTION} FILE (no "
                                 f"{ARDUCOPTER_DEFAULTS_NAME} next to {binary})")  # fmt: skip
    if "," in str(path):
        raise AutopilotError(f"ArduCopter defaults path {path} contains a comma (ArduPilot reads "
                             f"--defaults as a comma-separated list); move it")  # fmt: skip
    return path


_PX4_PARAM_NAME: Final = re.compile(r"[A-Z][A-Z0-9_]{0,15}")
_NUMBER: Final = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def parse_px4_params(text: str, source: str = "defaults") -> tuple[tuple[str, str], ...]:
    """A PX4 parameter file → ``(name, value)`` pairs for ``param set``.

    Lines: ``NAME VALUE`` (whitespace or one comma between), or QGroundControl's saved form
    ``SYSID COMPID NAME VALUE TYPE`` (tab separated); ``#`` starts a comment. Names are PX4's
    (upper case, ≤ 16 characters), values finite numbers; :data:`PX4_RESERVED_PARAMS` (sysid and
    home) are refused. A later line for the same name wins.

    Raises
    ------
    AutopilotError
        One line naming ``source``, the line number and what is wrong.
    """
    out: dict[str, str] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").split()
        if len(fields) == 5 and fields[0].isdigit() and fields[1].isdigit():
            fields = fields[2:4]  # QGC: vehicle id, component id, name, value, type
        where = f"PX4 defaults {source} line {number}"
        if len(fields) != 2:
            raise AutopilotError(f"{where}: expected 'NAME VALUE', got {raw.strip()!r}")
        name, value = fields
        if not _PX4_PARAM_NAME.fullmatch(name):
            raise AutopilotError(f"{where}: {name!r} is not a PX4 parameter name")
        if not _NUMBER.fullmatch(value) or not math.isfinite(float(value)):
            raise AutopilotError(f"{where}: value {value!r} of {name} is not a finite number")
        if name in PX4_RESERVED_PARAMS:
            raise AutopilotError(f"{where}: {name} is set by Hullwatch (sysid and home); remove it")
        out[name] = value
    return tuple(out.items())


# ---------------------------------------------------------------------------------------------
# Homes, ports, URLs (pure)


@dataclass(frozen=True, slots=True)
class Home:
    """A vehicle's home: WGS-84 degrees, metres AMSL, yaw in degrees from north."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    yaw_deg: float = 0.0

    @property
    def lat_e7(self) -> int:
        """Latitude in 1e-7 degrees (PX4_HOME_LAT must be an integer: SIH truncates decimals)."""
        return round(self.lat_deg * 1e7)

    @property
    def lon_e7(self) -> int:
        return round(self.lon_deg * 1e7)

    def arducopter_text(self) -> str:
        """``lat,lon,alt,yaw`` for ArduPilot's ``--home``."""
        return f"{self.lat_deg:.9f},{self.lon_deg:.9f},{self.alt_m:.3f},{self.yaw_deg:g}"


def fleet_homes(
    origin: GeodeticOrigin,
    vehicles: int,
    first: tuple[float, float, float] | None = None,
) -> tuple[Home, ...]:
    """The homes of the Hullwatch simulator's vehicles 1…N: a line east of ``first`` (lat, lon,
    alt; default the origin), ``HOME_SPACING_M`` apart, on the ground."""
    if vehicles < 1:
        raise ValueError(f"vehicles must be >= 1, got {vehicles}")
    lat, lon, alt = ned_to_geodetic(home_line_ned_m(first, origin, vehicles), origin)
    return tuple(Home(float(a), float(b), float(c)) for a, b, c in zip(lat, lon, alt, strict=True))


@dataclass(frozen=True, slots=True)
class BoundPort:
    """A port an instance binds on every interface: ``proto`` "tcp" or "udp"."""

    port: int
    proto: Literal["tcp", "udp"]
    what: str


def _check_index(stack: Stack, index: int) -> None:
    if (
        isinstance(index, bool)
        or not isinstance(index, int)
        or not 0 <= index < MAX_VEHICLES[stack]
    ):
        raise ValueError(f"{_LABELS[stack]} instance must be in [0, {MAX_VEHICLES[stack] - 1}], "
                         f"got {index!r}")  # fmt: skip


def companion_url(stack: Stack, index: int) -> str:
    """The companion's MAVLink URL for instance ``index``."""
    _check_index(stack, index)
    if stack == "arducopter":
        return f"tcp:127.0.0.1:{ARDUCOPTER_SERIAL0_BASE_PORT + ARDUCOPTER_STRIDE * index}"
    return f"udpin:127.0.0.1:{PX4_API_REMOTE_BASE_PORT + index}"


def gcs_urls(stack: Stack, vehicles: int) -> tuple[str, ...]:
    """The ground station's URL(s): one per ArduCopter vehicle, one shared by PX4's."""
    if stack == "px4":
        return (f"udpin:127.0.0.1:{PX4_GCS_PORT}",)
    return tuple(_arducopter_gcs_url(i) for i in range(vehicles))


def _arducopter_gcs_url(index: int) -> str:
    return f"tcp:127.0.0.1:{ARDUCOPTER_GCS_BASE_PORT + ARDUCOPTER_STRIDE * index}"


def instance_ports(stack: Stack, index: int) -> tuple[BoundPort, ...]:
    """The MAVLink ports instance ``index`` binds itself (the first is its readiness port)."""
    _check_index(stack, index)
    sysid = index + 1
    if stack == "arducopter":
        k = ARDUCOPTER_STRIDE * index
        return (
            BoundPort(ARDUCOPTER_SERIAL0_BASE_PORT + k, "tcp", f"ArduCopter SERIAL0 of {sysid}"),
            BoundPort(ARDUCOPTER_GCS_BASE_PORT + k, "tcp", f"ArduCopter SERIAL1 of {sysid}"),
            BoundPort(ARDUCOPTER_SERIAL2_BASE_PORT + k, "tcp", f"ArduCopter SERIAL2 of {sysid}"),
            BoundPort(_ARDUCOPTER_SIM_IN_BASE_PORT + k, "udp", f"ArduCopter sim input of {sysid}"),
        )
    return (
        BoundPort(PX4_API_LOCAL_BASE_PORT + index, "udp", f"PX4 API link of {sysid}"),
        BoundPort(PX4_GCS_LOCAL_BASE_PORT + index, "udp", f"PX4 GCS link of {sysid}"),
        BoundPort(_PX4_PAYLOAD_LOCAL_BASE_PORT + index, "udp", f"PX4 payload link of {sysid}"),
        BoundPort(_PX4_GIMBAL_LOCAL_BASE_PORT + index, "udp", f"PX4 gimbal link of {sysid}"),
        BoundPort(_PX4_SIH_DISPLAY_LOCAL_BASE_PORT + index, "udp", f"PX4 SIH display of {sysid}"),
    )


def _check_speedup(speedup: float) -> float:
    value = float(speedup)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
    return value


def arducopter_argv(
    binary: Path, defaults: Path, index: int, home: Home, *, speedup: float = 1.0, wipe: bool
) -> tuple[str, ...]:
    """ArduCopter SITL's command line for instance ``index`` (sysid ``index + 1``); ``wipe``
    (``-w``) drops the parameters stored in the working directory's eeprom.bin."""
    _check_index("arducopter", index)
    argv = [str(binary), "--model", "+", "--speedup", repr(_check_speedup(speedup)),
            "--defaults", str(defaults), "-I", str(index), "--sysid", str(index + 1),
            "--home", home.arducopter_text()]  # fmt: skip
    if wipe:
        argv.append("-w")
    return tuple(argv)


def px4_argv(binary: Path, romfs: Path, index: int, workdir: Path) -> tuple[str, ...]:
    """PX4's command line for instance ``index``: no shell (``-d``), working dir ``workdir``."""
    _check_index("px4", index)
    return (str(binary), "-i", str(index), "-d", "-w", str(workdir), str(romfs))


def px4_environment(home: Home, *, speedup: float = 1.0) -> dict[str, str]:
    """The variables PX4's rcS reads for an SIH quad at ``home`` (the altitude is a parameter,
    see :func:`px4_rc_params`)."""
    env = {
        "PX4_SYS_AUTOSTART": str(PX4_AIRFRAME),
        "PX4_SIMULATOR": "sihsim",
        "PX4_SIM_MODEL": _PX4_MODEL,
        "PX4_HOME_LAT": str(home.lat_e7),
        "PX4_HOME_LON": str(home.lon_e7),
    }
    if _check_speedup(speedup) != 1.0:
        env["PX4_SIM_SPEED_FACTOR"] = repr(float(speedup))
    return env


def px4_rc_params(
    index: int, home: Home, *, speedup: float = 1.0, extra: Iterable[tuple[str, str]] = ()
) -> str:
    """The ``px4-rc.params`` PX4's rcS sources (looked up on PATH, after the airframe, before
    the simulator starts): the link-loss timeouts scaled with the speedup (what rcS does with
    ``bc``, here without it), the user's defaults, then SIH_LOC_H0 = the home altitude."""
    s = _check_speedup(speedup)
    lines = ["#!/bin/sh", f"# Written by Hullwatch (gcs/autopilots.py) for PX4 instance {index}."]
    if s != 1.0:
        lines += [f"param set COM_DL_LOSS_T {max(1, round(10.0 * s))}",
                  f"param set COM_RC_LOSS_T {0.5 * s:.6g}",
                  f"param set COM_OF_LOSS_T {0.5 * s:.6g}",
                  f"param set COM_OBC_LOSS_T {5.0 * s:.6g}"]  # fmt: skip
    for name, value in extra:
        if not _PX4_PARAM_NAME.fullmatch(name) or not _NUMBER.fullmatch(value):
            raise ValueError(f"bad PX4 parameter {name!r} = {value!r}")
        lines.append(f"param set {name} {value}")
    if not math.isfinite(home.alt_m):
        raise ValueError(f"home altitude must be finite, got {home.alt_m!r}")
    lines.append(f"param set SIH_LOC_H0 {home.alt_m:.3f}")
    return "\n".join(lines) + "\n"


def px4_lock_files(index: int, lock_dir: Path = PX4_LOCK_DIR) -> tuple[Path, Path]:
    """PX4 instance ``index``'s machine-wide lock file and server socket."""
    return lock_dir / f"px4_lock-{index}", lock_dir / f"px4-sock-{index}"


# ---------------------------------------------------------------------------------------------
# Plans (pure)


@dataclass(frozen=True, slots=True, kw_only=True)
class InstancePlan:
    """Everything to start instance ``index`` (sysid ``index + 1``) of a fleet.

    ``argv`` starts it with its stored parameters kept; :meth:`command` with ``wipe`` drops them.
    ``env`` is set on top of the caller's environment (:func:`instance_environment`), ``files``
    (relative to ``workdir``, text) are written before every start.
    """

    stack: Stack
    index: int
    sysid: int
    home: Home
    argv: tuple[str, ...]
    wipe_argv: tuple[str, ...]
    wipe_files: tuple[str, ...]
    env: tuple[tuple[str, str], ...]
    path_prefix: Path | None
    files: tuple[tuple[str, str], ...]
    workdir: Path
    log: Path
    companion_url: str
    gcs_url: str
    ports: tuple[BoundPort, ...]

    def command(self, *, wipe: bool) -> tuple[str, ...]:
        return self.wipe_argv if wipe else self.argv


def instance_environment(plan: InstancePlan, base: Mapping[str, str]) -> dict[str, str]:
    """The environment of ``plan``'s process: ``base`` without PX4's own ``PX4_*`` variables
    (a stray PX4_SIM_SPEED_FACTOR or PX4_HOME_LAT must not leak in), plus the plan's."""
    env = {k: v for k, v in base.items() if not (plan.stack == "px4" and k.startswith("PX4_"))}
    env.update(plan.env)
    if plan.path_prefix is not None:
        rest = env.get("PATH", os.defpath)
        env["PATH"] = os.pathsep.join(
            [str(plan.path_prefix), rest] if rest else [str(plan.path_prefix)]
        )
    return env


@dataclass(frozen=True, slots=True, kw_only=True)
class FleetPlan:
    """N instances of one build in one run folder."""

    build: AutopilotBuild
    run_dir: Path
    speedup: float
    instances: tuple[InstancePlan, ...]

    @property
    def stack(self) -> Stack:
        return self.build.stack

    @property
    def companion_urls(self) -> tuple[str, ...]:
        return tuple(p.companion_url for p in self.instances)

    @property
    def gcs_urls(self) -> tuple[str, ...]:
        return gcs_urls(self.build.stack, len(self.instances))

    def summary(self) -> str:
        """One line for the launcher: what runs, with which defaults and speedup."""
        extra = f", defaults {self.build.defaults}" if self.build.defaults is not None else ""
        return (f"{len(self.instances)} × {self.build.label} ({self.build.binary}{extra}), "
                f"speedup {self.speedup:g}")  # fmt: skip

    def manifest(self) -> dict[str, Any]:
        """JSON-ready description for the run folder's ``run.json``."""
        return {
            "stack": self.build.stack,
            "binary": str(self.build.binary),
            "romfs": None if self.build.romfs is None else str(self.build.romfs),
            "defaults": None if self.build.defaults is None else str(self.build.defaults),
            "speedup": self.speedup,
            "gcs_urls": list(self.gcs_urls),
            "instances": [
                {
                    "sysid": p.sysid,
                    "instance": p.index,
                    "home": [p.home.lat_deg, p.home.lon_deg, p.home.alt_m],
                    "companion_url": p.companion_url,
                    "gcs_url": p.gcs_url,
                    "workdir": str(p.workdir),
                    "log": str(p.log),
                    "argv": list(p.wipe_argv),
                    "env": dict(p.env),
                }
                for p in self.instances
            ],
        }


def plan_fleet(
    build: AutopilotBuild,
    vehicles: int,
    run_dir: str | os.PathLike[str],
    origin: GeodeticOrigin,
    *,
    speedup: float = 1.0,
    first_home: tuple[float, float, float] | None = None,
) -> FleetPlan:
    """Plan ``vehicles`` instances of ``build`` in ``run_dir`` with the simulator's homes about
    ``origin`` (``scenario.origin``).

    Raises
    ------
    AutopilotError
        Too many vehicles for the stack, or a bad speedup (one line).
    """
    stack = build.stack
    limit = MAX_VEHICLES[stack]
    if isinstance(vehicles, bool) or not isinstance(vehicles, int) or not 1 <= vehicles <= limit:
        raise AutopilotError(f"{build.label} fleets have 1 to {limit} vehicles, got {vehicles!r}")
    try:
        s = _check_speedup(speedup)
    except (TypeError, ValueError) as exc:
        raise AutopilotError(str(exc)) from None
    run = Path(run_dir).absolute()
    if stack == "px4" and os.pathsep in str(run):
        # the rc script is found through PATH, which a ':' would split (SIH_LOC_H0 then silently
        # stays PX4's default)
        raise AutopilotError(f"PX4 run folder {run} contains {os.pathsep!r}; choose another")
    homes = fleet_homes(origin, vehicles, first_home)
    out: list[InstancePlan] = []
    for index, home in enumerate(homes):
        sysid = index + 1
        workdir = run / f"autopilot-{sysid}"
        if stack == "arducopter":
            assert build.defaults is not None
            keep = arducopter_argv(build.binary, build.defaults, index, home, speedup=s, wipe=False)
            wipe = arducopter_argv(build.binary, build.defaults, index, home, speedup=s, wipe=True)
            out.append(InstancePlan(
                stack=stack, index=index, sysid=sysid, home=home, argv=keep, wipe_argv=wipe,
                wipe_files=("eeprom.bin",), env=(), path_prefix=None, files=(),
                workdir=workdir, log=run / f"autopilot-{sysid}.log",
                companion_url=companion_url(stack, index), gcs_url=_arducopter_gcs_url(index),
                ports=instance_ports(stack, index),
            ))  # fmt: skip
        else:
            assert build.romfs is not None
            argv = px4_argv(build.binary, build.romfs, index, workdir)
            rc = px4_rc_params(index, home, speedup=s, extra=build.px4_params)
            out.append(InstancePlan(
                stack=stack, index=index, sysid=sysid, home=home, argv=argv, wipe_argv=argv,
                wipe_files=("parameters.bson", "parameters_backup.bson", "dataman"),
                env=tuple(px4_environment(home, speedup=s).items()),
                path_prefix=workdir / _PX4_RC_DIR,
                files=((f"{_PX4_RC_DIR}/px4-rc.params", rc),),
                workdir=workdir, log=run / f"autopilot-{sysid}.log",
                companion_url=companion_url(stack, index), gcs_url=gcs_urls(stack, 1)[0],
                ports=instance_ports(stack, index),
            ))  # fmt: skip
    return FleetPlan(build=build, run_dir=run, speedup=s, instances=tuple(out))


# ---------------------------------------------------------------------------------------------
# Sockets and locks


_TCP_LISTEN: Final = "0A"


def bound_ports(table: str, *, listening: bool) -> set[int]:
    """Local ports in a ``/proc/net/{tcp,tcp6,udp,udp6}`` table; with ``listening`` only the
    sockets in state LISTEN (TCP servers), else every socket's."""
    ports: set[int] = set()
    for row in table.splitlines()[1:]:
        fields = row.split()
        if len(fields) < 4 or ":" not in fields[1]:
            continue
        if listening and fields[3] != _TCP_LISTEN:
            continue
        with contextlib.suppress(ValueError):
            ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def _proc_ports(proto: str, *, listening: bool) -> set[int] | None:
    """Ports bound in this network namespace, or None where /proc/net is not available."""
    found: set[int] = set()
    seen = False
    for name in (proto, proto + "6"):
        try:
            text = Path("/proc/net", name).read_text()
        except OSError:
            continue
        seen = True
        found |= bound_ports(text, listening=listening)
    return found if seen else None


def first_port_conflict(ports: Iterable[BoundPort]) -> str | None:
    """One line naming the first port already taken on this machine (None: all free)."""
    for p in ports:
        kind = socket.SOCK_STREAM if p.proto == "tcp" else socket.SOCK_DGRAM
        probe = socket.socket(socket.AF_INET, kind)
        try:
            if kind == socket.SOCK_STREAM:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is fine
            probe.bind(("", p.port))
        except OSError as exc:
            reason = "is already in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            return (
                f"port {p.port}/{p.proto} ({p.what}) {reason}: another autopilot or ground "
                "station runs here (stop it, or run the fleet in a private network namespace)"
            )
        finally:
            probe.close()
    return None


def px4_lock_held(lock_file: Path) -> bool:
    """Whether a live process holds PX4's lock (a POSIX record lock, as PX4's posix main
    takes it). A missing file is not held."""
    try:
        fd = os.open(lock_file, os.O_RDWR)
    except FileNotFoundError:
        return False
    except OSError:
        return True  # cannot check: leave it alone
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.lockf(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def clear_stale_px4_lock(index: int, lock_dir: Path = PX4_LOCK_DIR) -> bool:
    """Remove instance ``index``'s lock file and socket unless a live PX4 holds the lock;
    return False (and remove nothing) when one does."""
    lock, sock = px4_lock_files(index, lock_dir)
    if px4_lock_held(lock):
        return False
    for path in (lock, sock):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    return True


# ---------------------------------------------------------------------------------------------
# Processes


@dataclass
class _Running:
    popen: subprocess.Popen[bytes]
    started_s: float


def _exited(popen: subprocess.Popen[bytes]) -> bool:
    """Whether the process ended, without reaping it (its pid, hence its process group id,
    stays reserved until :func:`_reap`)."""
    if popen.returncode is not None:
        return True
    try:
        return os.waitid(os.P_PID, popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def _exit_code(popen: subprocess.Popen[bytes]) -> str:
    """An ended process's exit code as text (−N: killed by signal N), still without reaping."""
    if popen.returncode is not None:
        return str(popen.returncode)
    try:
        info = os.waitid(os.P_PID, popen.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:
        return "?"
    if info is None:
        return "?"
    return str(info.si_status if info.si_code == os.CLD_EXITED else -info.si_status)


def _signal_group(popen: subprocess.Popen[bytes], sig: int) -> None:
    if popen.returncode is not None:
        return  # reaped: the group id may belong to someone else now
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(popen.pid, sig)


def _wait_exited(popen: subprocess.Popen[bytes], deadline_s: float) -> bool:
    while not _exited(popen):
        if time.monotonic() >= deadline_s:
            return False
        time.sleep(_POLL_S)
    return True


def _reap(popen: subprocess.Popen[bytes]) -> int | None:
    """Kill what is left of the group (the leader is a zombie: the group id is still ours), then
    collect the exit code."""
    _signal_group(popen, signal.SIGKILL)
    try:
        return popen.wait(timeout=_KILL_WAIT_S)
    except subprocess.TimeoutExpired:
        return None


class AutopilotFleet:
    """Runs a :class:`FleetPlan`: one process group per instance (its own session).

    Use as a context manager (``with AutopilotFleet(plan) as fleet: fleet.start()``) or call
    :meth:`stop_all` in a ``finally``. Indices are instance numbers ``0 … N−1`` (sysid − 1).
    ``lock_dir`` is where PX4 keeps its lock files (``/tmp``; changeable for tests only).
    """

    def __init__(self, plan: FleetPlan, *, lock_dir: Path = PX4_LOCK_DIR) -> None:
        self.plan = plan
        self._lock_dir = lock_dir
        self._running: dict[int, _Running] = {}
        self._started = False

    # ---------------------------------------------------------------- queries

    def __len__(self) -> int:
        return len(self.plan.instances)

    def instance(self, index: int) -> InstancePlan:
        if not 0 <= index < len(self.plan.instances):
            raise IndexError(f"no autopilot instance {index} (fleet of {len(self)})")
        return self.plan.instances[index]

    @property
    def companion_urls(self) -> tuple[str, ...]:
        return self.plan.companion_urls

    @property
    def gcs_urls(self) -> tuple[str, ...]:
        return self.plan.gcs_urls

    def companion_url(self, index: int) -> str:
        return self.instance(index).companion_url

    def pid(self, index: int) -> int | None:
        run = self._running.get(index)
        return None if run is None else run.popen.pid

    def alive(self, index: int) -> bool:
        self.instance(index)
        run = self._running.get(index)
        return run is not None and not _exited(run.popen)

    def last_line(self, index: int) -> str:
        """The last non-empty line of the instance's log ('' if none)."""
        try:
            with self.instance(index).log.open("rb") as handle:
                handle.seek(0, os.SEEK_END)
                handle.seek(max(0, handle.tell() - 4096))
                tail = handle.read().decode(errors="replace")
        except OSError:
            return ""
        lines = [x.strip() for x in tail.splitlines() if x.strip()]
        return lines[-1] if lines else ""

    # ---------------------------------------------------------------- starting

    def start(self, *, wipe: bool = True) -> None:
        """Start every instance (they boot concurrently). ``wipe``: stored parameters from an
        earlier run in the same folders are dropped (the defaults file applies afresh).

        Raises
        ------
        AutopilotError
            A port taken, a PX4 instance number in use on this machine, a process that cannot be
            started; whatever was started is stopped again.
        """
        if self._started:
            raise AutopilotError("this autopilot fleet was already started")
        self._started = True
        for plan in self.plan.instances:
            conflict = first_port_conflict(plan.ports)
            if conflict is not None:
                raise AutopilotError(conflict)
        try:
            for plan in self.plan.instances:
                self._spawn(plan, wipe=wipe, append=False)
        except BaseException:
            self.stop_all()
            raise

    def _spawn(self, plan: InstancePlan, *, wipe: bool, append: bool) -> None:
        if plan.stack == "px4" and not clear_stale_px4_lock(plan.index, self._lock_dir):
            lock = px4_lock_files(plan.index, self._lock_dir)[0]
            raise AutopilotError(
                f"PX4 instance {plan.index} already runs on this machine ({lock} is locked): stop "
                "it, or run the fleet in a private mount namespace with its own /tmp"
            )
        try:
            plan.workdir.mkdir(parents=True, exist_ok=True)
            if wipe:
                for name in plan.wipe_files:
                    with contextlib.suppress(FileNotFoundError):
                        (plan.workdir / name).unlink()
            for name, text in plan.files:
                target = plan.workdir / name
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(text)
            log = plan.log.open("ab" if append else "wb")
        except OSError as exc:
            raise AutopilotError(f"cannot prepare {plan.workdir}: {exc.strerror or exc}") from None
        try:
            popen = subprocess.Popen(
                list(plan.command(wipe=wipe)),
                cwd=plan.workdir,
                env=instance_environment(plan, os.environ),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own group: stopped as one, never by Ctrl-C
            )
        except OSError as exc:
            raise AutopilotError(f"cannot start {self.plan.build.label} {plan.argv[0]}: "
                                 f"{exc.strerror or exc}") from None  # fmt: skip
        finally:
            log.close()  # the child has its own descriptor
        self._running[plan.index] = _Running(popen, time.monotonic())

    def wait_ready(self, timeout_s: float = 30.0, indices: Iterable[int] | None = None) -> None:
        """Wait until every instance (or those of ``indices``) has bound its MAVLink port
        (ArduCopter: SERIAL0 listening; PX4: the API link's UDP port), read from /proc/net so no
        client connects (where /proc/net is missing: until it runs). No MAVLink is exchanged:
        heartbeats, GPS and home come later (PX4 ~1 s, ArduCopter ~20 s at speedup 1 for home).

        Raises
        ------
        AutopilotError
            An instance exited (with the last line of its log) or was not ready in time.
        """
        pending = list(range(len(self)) if indices is None else indices)
        deadline = time.monotonic() + timeout_s
        while True:
            tcp = _proc_ports("tcp", listening=True)
            udp = _proc_ports("udp", listening=False)
            for index in list(pending):
                plan = self.instance(index)
                if not self.alive(index):
                    raise AutopilotError(self._death(index))
                port = plan.ports[0]
                table = tcp if port.proto == "tcp" else udp
                if table is None or port.port in table:
                    pending.remove(index)
            if not pending:
                return
            if time.monotonic() >= deadline:
                plan = self.instance(pending[0])
                raise AutopilotError(
                    f"{self.plan.build.label} {plan.sysid} did not open {plan.ports[0].proto} "
                    f"port {plan.ports[0].port} within {timeout_s:g} s: "
                    f"{self.last_line(pending[0]) or 'no output'} (log {plan.log})"
                )
            time.sleep(0.05)

    def _death(self, index: int) -> str:
        plan = self.instance(index)
        run = self._running.get(index)
        code = "?" if run is None else _exit_code(run.popen)
        return (f"{self.plan.build.label} {plan.sysid} exited (code {code}): "
                f"{self.last_line(index) or 'no output'} (log {plan.log})")  # fmt: skip

    # ---------------------------------------------------------------- stopping

    def _stop(self, indices: Sequence[int], sig: int, wait_s: float) -> dict[int, int | None]:
        runs = {i: self._running[i] for i in indices if i in self._running}
        for run in runs.values():
            if not _exited(run.popen):
                _signal_group(run.popen, sig)
        deadline = time.monotonic() + wait_s
        killed: set[int] = set()
        for i, run in runs.items():
            if not _wait_exited(run.popen, deadline):
                _signal_group(run.popen, signal.SIGKILL)
                killed.add(i)
        kill_deadline = time.monotonic() + _KILL_WAIT_S
        codes: dict[int, int | None] = {}
        for i, run in runs.items():
            _wait_exited(run.popen, kill_deadline)
            code = _reap(run.popen)
            codes[i] = None if i in killed else code
            del self._running[i]
            if self.plan.stack == "px4":
                clear_stale_px4_lock(i, self._lock_dir)
        return codes

    def kill(
        self, index: int, *, sig: int = signal.SIGTERM, wait_s: float = STOP_WAIT_S
    ) -> int | None:
        """Stop one instance: ``sig`` (SIGKILL simulates a crash) to its process group, up to
        ``wait_s``, then SIGKILL. Returns its exit code (None if it had to be killed or was not
        running); PX4's lock files are removed."""
        self.instance(index)
        return self._stop([index], sig, wait_s).get(index)

    def restart(self, index: int, *, wipe: bool = False) -> None:
        """Stop instance ``index`` if it runs and start it again in the same working directory
        (ArduCopter keeps eeprom.bin, PX4 its parameters, unless ``wipe``); its log is appended
        to."""
        plan = self.instance(index)
        if index in self._running:
            self.kill(index)
        conflict = first_port_conflict(plan.ports)
        if conflict is not None:
            raise AutopilotError(conflict)
        self._spawn(plan, wipe=wipe, append=True)

    def stop_all(self, wait_s: float = STOP_WAIT_S) -> dict[int, int | None]:
        """SIGTERM every instance, wait up to ``wait_s`` for all, SIGKILL the rest; leaves no
        process and (PX4) no lock file. Returns exit codes by instance (None: killed)."""
        return self._stop(sorted(self._running), signal.SIGTERM, wait_s)

    def __enter__(self) -> AutopilotFleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()
