"""The bounded stream reader: the unpickler's input, never read past the size checked at open."""

from __future__ import annotations

import io
from typing import Any

#: read buffer of the pickle stream (the unpickler prefetches 128 KiB at a time through peek)
_READ_BUFFER = 1 << 20


class _BoundedReader:
    """The unpickler's input: the open file, never read past the size checked when it was
    opened, so no length field inside a hostile stream makes a read ask for more than the
    file holds (a short read is then a truncated pickle)."""

    def __init__(self, fh: io.BufferedReader, size: int) -> None:
        self._fh = fh
        self._left = size

    def _cap(self, n: int | None) -> int:
        return self._left if n is None or n < 0 or n > self._left else n

    def _took(self, data: bytes) -> bytes:
        self._left -= len(data)
        return data

    def read(self, n: int | None = -1) -> bytes:
        return self._took(self._fh.read(self._cap(n)))

    def readline(self, limit: int | None = -1) -> bytes:
        return self._took(self._fh.readline(self._cap(limit)))

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf).cast("B")
        n = self._fh.readinto(view[: self._cap(len(view))]) or 0
        self._left -= n
        return n

    def peek(self, n: int = 0) -> bytes:
        return self._fh.peek(n)[: self._left]

    def skip(self, n: int) -> int:
        """Move past ``n`` bytes without reading them; returns their file offset. Raises
        EOFError if the file holds fewer."""
        if n > self._left:
            raise EOFError
        offset = self._fh.tell()
        self._fh.seek(n, io.SEEK_CUR)
        self._left -= n
        return offset

    def read_at(self, offset: int, n: int) -> bytearray:
        """``n`` bytes at file ``offset`` into a new buffer; the stream position is kept."""
        out = bytearray(n)
        view = memoryview(out)
        here = self._fh.tell()
        try:
            self._fh.seek(offset)
            got = 0
            while got < n:
                k = self._fh.readinto(view[got:])
                if not k:
                    raise EOFError
                got += k
        finally:
            view.release()
            self._fh.seek(here)
        return out
