"""Large counted strings left in the file (:class:`_LazyPayload`), read when their array is
built."""

from __future__ import annotations

import codecs
from typing import Any

from core.safe_pickle._reader import _BoundedReader
from core.safe_pickle._refusal import _Refused

#: lazy payload kinds whose file bytes are the array data as they stand
_RAW_KINDS = ("bytes", "bytearray", "latin1")
#: chunk of a lazy payload decoded at a time (UTF-8 text of a Python 3 protocol-2 pickle)
_DECODE_CHUNK = 1 << 22


class _LazyPayload:
    """A counted string still in the file: ``n`` bytes at ``offset``.

    ``kind``: ``"bytes"`` / ``"bytearray"`` (raw), ``"latin1"`` (Python 2 ``str``, read with
    encoding latin-1: the bytes are the text), ``"utf8"`` (``str``), ``"utf8-latin1"`` (the
    latin-1 encoding of UTF-8 text: ``_codecs.encode(text, 'latin1')`` of a Python 3
    protocol-2 pickle).
    """

    __slots__ = ("kind", "n", "offset", "source")

    def __init__(self, source: _BoundedReader, offset: int, n: int, kind: str) -> None:
        self.source, self.offset, self.n, self.kind = source, offset, n, kind

    @staticmethod
    def convert(data: bytes, kind: str) -> Any:
        if kind == "latin1":
            return data.decode("latin1")
        if kind == "utf8":
            return str(data, "utf-8", "surrogatepass")
        return bytearray(data) if kind == "bytearray" else data

    def encoded_latin1(self) -> _LazyPayload:
        kind = "bytes" if self.kind == "latin1" else "utf8-latin1"
        return _LazyPayload(self.source, self.offset, self.n, kind)

    def read_as_object(self) -> Any:
        """The Python object the pickle meant (``bytes``, ``bytearray`` or ``str``)."""
        if self.kind == "utf8-latin1":
            return bytes(self.read_as_bytes(None))
        buf = self.source.read_at(self.offset, self.n)
        return self.convert(bytes(buf), self.kind) if self.kind != "bytearray" else buf

    def read_as_bytes(self, size: int | None) -> bytearray:
        """The payload as array data (a fresh writable buffer). ``size``: the bytes the array
        needs; a payload of another size is refused without reading it (raw kinds)."""
        if self.kind in _RAW_KINDS:
            if size is not None and size != self.n:
                raise _Refused(f"array data has {self.n} bytes, the array needs {size}")
            return self.source.read_at(self.offset, self.n)
        if self.kind == "utf8":  # a str as array data: its latin-1 encoding
            return self.encoded_latin1().read_as_bytes(size)
        return self._utf8_to_latin1(size)

    def _utf8_to_latin1(self, size: int | None) -> bytearray:
        decoder = codecs.getincrementaldecoder("utf-8")("surrogatepass")
        out = bytearray(size if size is not None else 0)
        filled, pos, end = 0, self.offset, self.offset + self.n
        while pos < end:
            step = min(_DECODE_CHUNK, end - pos)
            chunk = self.source.read_at(pos, step)
            pos += step
            try:
                piece = decoder.decode(chunk, final=pos >= end).encode("latin1")
            except UnicodeError as err:
                raise _Refused("array data is not latin-1 text") from err
            if size is None:
                out += piece
            elif filled + len(piece) > size:
                raise _Refused(f"array data has more than the {size} bytes the array needs")
            else:
                out[filled : filled + len(piece)] = piece
            filled += len(piece)
        if size is not None and filled != size:
            raise _Refused(f"array data has {filled} bytes, the array needs {size}")
        return out
