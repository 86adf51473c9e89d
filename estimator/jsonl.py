"""Append-only JSON Lines record files (docs/design.md §6), cheap enough for a 10 Hz loop.

A companion writes one record per filter step, with the fused messages' information matrices
in it: ~7 kB a line. ``json.dumps`` takes ~130 µs for that (a tenth of the companion's CPU per
step); orjson takes ~6 µs and serialises numpy arrays and scalars itself. Floats are written in
their shortest round-trip form, so a reader gets the very float64 back (replay relies on it).

Non-finite floats are written as ``null`` (JSON has no NaN): a reader then fails loudly on a
missing number instead of parsing the non-standard ``NaN`` token.

The file is opened for appending: a companion restarted into the same folder adds to its
records instead of truncating what the first run wrote. A last line cut short by a kill (no
final newline) is cut off first, so the new records do not glue onto it. Buffered lines go to
the file in one write of whole lines.

A write that fails (the disk is full, the folder went away) stops the recording with one
warning line; the process keeps running, and :attr:`JsonlWriter.failed` says why.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import orjson

__all__ = ["JsonlWriter", "dumps"]

_LOG = logging.getLogger(__name__)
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
        self._buffer: list[bytes] = []
        self.lines = 0
        self.failed: str | None = None
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        _cut_torn_tail(path, self._fd)

    def write(self, record: Mapping[str, Any]) -> None:
        """Append one record (ignored once closed or failed)."""
        if self._fd is None:
            return
        self._buffer.append(dumps(record))
        self.lines += 1
        if len(self._buffer) >= self._flush_every:
            self.flush()

    def flush(self) -> None:
        """Write buffered lines to the file."""
        if self._fd is None or not self._buffer:
            return
        data = memoryview(b"".join(self._buffer))
        self._buffer.clear()
        try:
            while data:
                data = data[os.write(self._fd, data) :]
        except OSError as exc:
            self.failed = exc.strerror or str(exc)
            _LOG.warning(
                "%s: recording stopped: %s (%d lines written)", self.path, self.failed, self.lines
            )
            self._close_fd()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self.flush()
        self._close_fd()

    def _close_fd(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                os.close(fd)


def _cut_torn_tail(path: Path, fd: int) -> None:
    """Cut a last line without its newline (a write cut short by a kill) off the file."""
    size = os.fstat(fd).st_size
    if size == 0:
        return
    with path.open("rb") as f:
        f.seek(max(0, size - 1))
        if f.read(1) == b"\n":
            return
        keep = 0
        chunk = 65536
        end = size
        while end > 0:
            start = max(0, end - chunk)
            f.seek(start)
            block = f.read(end - start)
            at = block.rfind(b"\n")
            if at >= 0:
                keep = start + at + 1
                break
            end = start
    os.ftruncate(fd, keep)
