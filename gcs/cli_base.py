"""What every ``hullwatch-gcs`` subcommand parses with: the one-line-error parser and the exit
codes.

Below :mod:`gcs.cli` and every subcommand module (``gcs.cli`` imports the subcommands, they
import this): light enough for ``hullwatch-gcs --help`` (argparse and the pure value parsers
only).

=====  =====================================================================
code   meaning
=====  =====================================================================
0      success (accepted by every vehicle addressed)
1      other failure (port in use, host unknown, a malformed reply)
2      bad input (malformed URL, unknown mode, bad sysid, bad flag …)
3      refused (a COMMAND_ACK other than ACCEPTED, or a companion's denial)
4      timeout (no acknowledgement, or nothing heard on the link)
5      no such vehicle
=====  =====================================================================
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn

from estimator.core import cli_values

__all__ = [
    "EXIT_FAILURE",
    "EXIT_NO_VEHICLE",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_TIMEOUT",
    "EXIT_USAGE",
    "OneLineParser",
]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_REFUSED = 3
EXIT_TIMEOUT = 4
EXIT_NO_VEHICLE = 5


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (and exit code 2); its help shows every
    option's default and keeps the examples epilog as written."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", cli_values.HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")
