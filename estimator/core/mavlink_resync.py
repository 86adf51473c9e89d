"""Skip non-MAVLink bytes at C speed in a pymavlink parser, with the messages unchanged.

pymavlink's robust parser steps over bytes that cannot start a frame one at a time in Python
(``while buf[i] not in (0xFD, 0xFE): i += 1``): hostile or noisy input — random bytes, the tail
of a frame with a bad CRC — costs a loop turn per byte (the MAVLink fuzz corpus parses 1.3 to
1.6 times faster without it). :func:`resync_fast` has one parser find the next magic byte with a
regular expression and
return the same ``BAD_DATA`` ("Bad prefix", the same bytes) pymavlink would, so every counter a
receiver keeps stays what it was. It takes the parser object and imports no pymavlink itself
(each package keeps its one pymavlink adapter, and the simulator may use it: no I/O here).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any, Final

__all__ = ["resync_fast"]

_MAGIC: Final = re.compile(rb"[\xfd\xfe]")  # MAVLink 2, MAVLink 1 start bytes
_MAGIC_BYTES: Final = frozenset((0xFD, 0xFE))


def resync_fast(mav: Any) -> Any:
    """Make ``mav`` (a pymavlink ``MAVLink`` of any dialect) skip junk in one step; returns it.

    Only the robust parser's "Bad prefix" path is replaced; frames are parsed by pymavlink as
    before (a parser without ``robust_parsing`` is left to pymavlink entirely).
    """
    plain = mav.parse_char
    dialect = type(mav).parse_char.__globals__  # the parser's own dialect module
    bad_data = dialect["MAVLink_bad_data"]
    after_junk = dialect["HEADER_LEN_V1"] + 2  # what pymavlink expects after a bad prefix
    callbacks = getattr(mav, "_MAVLink__callbacks", None)

    def parse_char(c: Sequence[int]) -> Any:
        if not mav.robust_parsing:
            return plain(c)
        if c:
            mav.buf.extend(c)
            mav.total_bytes_received += len(c)
        buf, start = mav.buf, mav.buf_index
        if start >= len(buf) or buf[start] in _MAGIC_BYTES:
            return plain(b"")
        found = _MAGIC.search(buf, start + 1)
        end = len(buf) if found is None else found.start()
        mav.buf_index = end
        mav.expected_length = after_junk
        mav.total_receive_errors += 1
        m = bad_data(buf[start:end], "Bad prefix")
        mav.total_packets_received += 1
        if callbacks is not None:
            callbacks(m)
        if end == len(buf):  # pymavlink frees an emptied buffer
            mav.buf = bytearray()
            mav.buf_index = 0
        return m

    mav.parse_char = parse_char
    return mav
