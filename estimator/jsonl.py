"""Append-only JSON Lines record files (docs/design.md §6), cheap enough for a 10 Hz loop.

A companion writes one record per filter step, with the fused messages' information matrices
in it: ~7 kB a line. ``json.dumps`` takes ~130 µs for that (a tenth of the companion's CPU per
step); orjson takes ~6 µs and serialises numpy arrays and scalars itself. Floats are written in
their shortest round-trip form, so a reader gets the very float64 back (replay relies on it).

Non-finite floats are written as ``null`` (JSON has no NaN): a reader then fails loudly on a
missing number instead of parsing the non-standard ``NaN`` token.

The file is opened for appending: a companion restarted into the same folder adds to its
records instead of truncating what the first run wrote.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

__all__ = ["JsonlWriter", "dumps"]

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_APPEND_NEWLINE


def _default(value: object) -> object:
    if isinstance(value, np.ndarray):  # non-contiguous views, other dtypes
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(record: Mapping[str, Any]) -> bytes:
    """One JSON line (UTF-8, newline-terminated) for ``record``.

    Raises
    ------
    TypeError
        If a value cannot be written as JSON.
    """
    try:
        return orjson.dumps(record, default=_default, option=_OPTIONS)
    except orjson.JSONEncodeError as exc:
        raise TypeError(f"record is not JSON serialisable: {exc}") from None


class JsonlWriter:
    """Appends records to ``path``, flushing every ``flush_every`` lines and on close.

    Parameters
    ----------
    path : Path
        The file; its folder is created.
    flush_every : int
        Lines buffered before a flush (readable while running; cheap at 10 Hz).
    """

    def __init__(self, path: Path, *, flush_every: int = 10) -> None:
        if flush_every < 1:
            raise ValueError("flush_every must be >= 1")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._flush_every = flush_every
        self._pending = 0
        self.lines = 0
        self._file: IO[bytes] | None = path.open("ab")

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (ignored once closed)."""
        if self._file is None:
            return
        self._file.write(dumps(record))
        self.lines += 1
        self._pending += 1
        if self._pending >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Write buffered lines to the file."""
        if self._file is not None:
            self._file.flush()
            self._pending = 0

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if self._file is not None:
            self._file.flush()
            self._file.close()
            self._file = None
