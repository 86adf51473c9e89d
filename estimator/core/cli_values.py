"""Command-line value parsers shared by hullwatch-sim, hullwatch-companion and hullwatch-gcs.

Pure text → value functions for argparse's ``type=``: a bad value raises
:class:`argparse.ArgumentTypeError` with a short reason, which every program prints as one line
and exit code 2. (In the core so that vehicle_sim, which may import only estimator's core and
protocol, shares them too.)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from estimator.core.signing import PASSPHRASE_ENV, key_from_passphrase

if TYPE_CHECKING:  # frames imports numpy: at run time only where an origin is parsed
    from estimator.core.frames import GeodeticOrigin


def real(text: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """A finite number, ``> minimum`` (``strict``) or ``>= minimum``."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        relation = ">" if strict else ">="
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number {relation} {minimum:g}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return real(text, minimum=0.0, strict=True)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return real(text, minimum=0.0)


def finite_float(text: str) -> float:
    """Any finite number."""
    return real(text)


def north_east(text: str) -> tuple[float, float]:
    """``N,E``: a horizontal position in metres (two finite numbers)."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not NORTH,EAST in metres")
    return (real(parts[0].strip()), real(parts[1].strip()))


def integer_in(
    low: int, high: int | None = None, *, what: str = "", unit: str = ""
) -> Callable[[str], int]:
    """A parser of integers in [low, high] (no upper bound when ``high`` is None)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            bounds = f"in [{low}, {high}]" if high is not None else f">= {low}"
            label = f"{what} " if what else ""
            raise argparse.ArgumentTypeError(f"{label}{value} must be {bounds}{unit}")
        return value

    return parse


#: A UDP/TCP port number, 0 (any) to 65535.
port = integer_in(0, 65535, what="port")


def origin(text: str) -> GeodeticOrigin:
    """The fleet origin ``LAT,LON,ALT`` (decimal degrees, m AMSL), e.g. ``-35.36,149.16,584``."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected LAT,LON,ALT (decimal degrees, metres AMSL)"
        )
    lat, lon, alt = (real(p) for p in parts)
    from estimator.core.frames import GeodeticOrigin

    try:
        return GeodeticOrigin(lat_deg=lat, lon_deg=lon, alt_m=alt)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def signing_key(data: bytes, source: str) -> bytes:
    """A MAVLink 2 signing key from a key file's bytes: 32 raw bytes or 64 hex characters."""
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    raise ValueError(f"{source}: a signing key must be 32 raw bytes or 64 hex characters")


def add_signing_arguments(parser: argparse.ArgumentParser) -> None:
    """The "MAVLink signing" group: ``--signing-key FILE`` or ``--signing-passphrase TEXT``.

    Without either, the passphrase is read from the environment variable
    ``HULLWATCH_SIGNING_PASSPHRASE`` (if set), which keeps it out of ``ps``; read the result
    with :func:`signing_key_from_args`.
    """
    group = parser.add_argument_group(
        "MAVLink signing",
        "sign every MAVLink 2 message and reject unsigned, wrongly signed and replayed ones "
        f"(default: off, or the passphrase in ${PASSPHRASE_ENV})",
    )
    exclusive = group.add_mutually_exclusive_group()
    exclusive.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="32-byte signing key file (raw 32 bytes or 64 hex characters)",
    )
    exclusive.add_argument(
        "--signing-passphrase",
        default=None,
        metavar="TEXT",
        help="derive the key as MAVProxy and QGroundControl do (SHA-256 of TEXT); visible in "
        f"ps: prefer ${PASSPHRASE_ENV}",
    )


def signing_key_from_args(
    args: argparse.Namespace,
    *,
    read_bytes: Callable[[Path], bytes],
    environ: Mapping[str, str],
) -> bytes | None:
    """The key of :func:`add_signing_arguments`: the file, the passphrase, the environment, or
    None. Raises ValueError (one line) for a bad file or an empty passphrase."""
    if args.signing_key is not None:
        return signing_key(read_bytes(args.signing_key), str(args.signing_key))
    if args.signing_passphrase is not None:
        return key_from_passphrase(args.signing_passphrase)
    from_env = environ.get(PASSPHRASE_ENV)
    if from_env is not None:
        try:
            return key_from_passphrase(from_env)
        except ValueError:
            raise ValueError(f"${PASSPHRASE_ENV} is set but empty") from None
    return None


# --------------------------------------------------------------------------- help and version


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows every option's default, and keeps an ``examples:`` epilog as written.

    An option whose help already says ``default`` is left alone; otherwise its help ends with
    ``(default: X)`` — ``off`` for a flag, ``none`` for an option that is unset by default.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or "default" in text or action.default is argparse.SUPPRESS:
            return text
        if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction):
            shown = "off" if isinstance(action, argparse._StoreTrueAction) else "on"
        elif isinstance(action, argparse._VersionAction | argparse._HelpAction):
            return text
        elif action.default is None:
            shown = "none"
        else:
            shown = "%(default)s"
        return f"{text} (default: {shown})" if text else f"(default: {shown})"

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)


def examples(*lines: str) -> str:
    """An epilog of example command lines (shown as written, after the options)."""
    return "examples:\n" + "".join(f"  {line}\n" for line in lines)


def package_version() -> str:
    """Hullwatch's installed version (package metadata), ``unknown`` when not installed."""
    from importlib import metadata

    try:
        return metadata.version("hullwatch")
    except metadata.PackageNotFoundError:
        return "unknown"


class _Version(argparse.Action):
    """``--version``: reads the package metadata only when asked (it costs ~20 ms to import)."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        print(f"{parser.prog} {package_version()}")  # to stdout, as argparse's version action
        parser.exit(0)


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: ``PROG VERSION`` from the package metadata, exit 0."""
    parser.add_argument(
        "--version", action=_Version, nargs=0, default=argparse.SUPPRESS,
        help="print the program's version and exit",
    )  # fmt: skip
