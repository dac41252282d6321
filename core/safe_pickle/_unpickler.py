"""The opcode loop: the pure-Python unpickler with the allowlist, an opcode budget and lazy
large strings."""

from __future__ import annotations

import io
import pickle
import struct
from typing import Any

from core.safe_pickle._allowlist import ALLOWED_GLOBALS
from core.safe_pickle._limits import LAZY_PAYLOAD_BYTES, MAX_OPCODES
from core.safe_pickle._load_state import _LOAD
from core.safe_pickle._payload import _LazyPayload
from core.safe_pickle._reader import _BoundedReader
from core.safe_pickle._refusal import _Refused


class RestrictedUnpickler(pickle._Unpickler):  # noqa: SLF001 - the Python unpickler, on purpose
    """The pure-Python unpickler with ``find_class`` resolving only :data:`ALLOWED_GLOBALS`.

    Nothing is imported: the lookup is a dictionary of (module, name) pairs, so even the
    import side effects of a named module are avoided. Persistent ids and out-of-band buffers
    are refused by the base class (no ``persistent_load`` / ``buffers`` are given).

    Unlike ``pickle.Unpickler`` (C), this one lets byte strings of at least
    :data:`LAZY_PAYLOAD_BYTES` outside a frame stay in the file (:class:`_LazyPayload`) and
    tells the array builder under which dict key an array is stored, so a loader can refuse
    an array by its shape before its data is read (``check_array`` of :func:`load_pickle`).
    Streams are limited to :data:`MAX_OPCODES` opcodes.
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # noqa: SLF001

    def __init__(self, file: _BoundedReader, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self._source = file

    def find_class(self, module: str, name: str) -> Any:
        guard = ALLOWED_GLOBALS.get((module, name))
        if guard is None:
            raise _Refused(
                f"refused global {module}.{name} (only numpy arrays, numbers and plain "
                "containers may be unpickled)"
            )
        return guard

    def load(self) -> Any:
        """Read one pickled object (the base class's loop, with an opcode budget)."""
        self._unframer = pickle._Unframer(self._file_read, self._file_readline)  # noqa: SLF001
        self.read = self._unframer.read
        self.readinto = self._unframer.readinto
        self.readline = self._unframer.readline
        self.metastack = []
        self.stack: list[Any] = []
        self.append = self.stack.append
        self.proto = 0
        read, dispatch = self.read, self.dispatch
        budget = MAX_OPCODES
        try:
            while True:
                key = read(1)
                if not key:
                    raise EOFError
                budget -= 1
                if budget < 0:
                    raise _Refused(f"more than {MAX_OPCODES} pickle opcodes (not a data file "
                                   "of arrays)")
                op = dispatch.get(key[0])
                if op is None:
                    raise pickle.UnpicklingError(f"invalid load key {key!r}")
                op(self)
        except pickle._Stop as stop:  # noqa: SLF001
            return stop.value

    # -- the dict key an array is built under (stack: [..., key, target, state/args])

    def _note_key(self) -> None:
        load = _LOAD.get(None)
        if load is not None:
            st = self.stack
            load.key = st[-3] if len(st) >= 3 and isinstance(st[-3], str) else None

    def _load_build(self) -> None:
        self._note_key()
        pickle._Unpickler.load_build(self)  # noqa: SLF001

    def _load_reduce(self) -> None:
        self._note_key()
        pickle._Unpickler.load_reduce(self)  # noqa: SLF001

    # -- counted strings: lazy when long and outside a frame

    def _counted(self, width: int, kind: str) -> None:
        fmt = {4: "<i" if kind == "latin1" else "<I", 8: "<Q"}[width]
        head = self.read(width)
        if len(head) < width:
            raise EOFError
        (n,) = struct.unpack(fmt, head)
        if n < 0:
            raise pickle.UnpicklingError("negative byte count")
        if n >= LAZY_PAYLOAD_BYTES and self._outside_frame():
            self.append(_LazyPayload(self._source, self._source.skip(n), n, kind))
            return
        data = self.read(n)
        if len(data) < n:
            raise EOFError
        self.append(_LazyPayload.convert(bytes(data), kind))

    def _outside_frame(self) -> bool:
        frame = self._unframer.current_frame
        if frame is None:
            return True
        pos = frame.tell()
        end = frame.seek(0, io.SEEK_END)
        frame.seek(pos)
        if pos < end:
            return False  # the string is in the frame (or crosses its end: an error later)
        self._unframer.current_frame = None
        return True

    def _load_binstring(self) -> None:
        self._counted(4, "latin1")

    def _load_binbytes(self) -> None:
        self._counted(4, "bytes")

    def _load_binbytes8(self) -> None:
        self._counted(8, "bytes")

    def _load_bytearray8(self) -> None:
        self._counted(8, "bytearray")

    def _load_binunicode(self) -> None:
        self._counted(4, "utf8")

    def _load_binunicode8(self) -> None:
        self._counted(8, "utf8")

    def _load_newobj(self) -> None:
        if not isinstance(self.stack[-2] if len(self.stack) >= 2 else None, type):
            raise _Refused("NEWOBJ class argument must be a type (allowed globals are "
                           "functions)")
        pickle._Unpickler.load_newobj(self)  # noqa: SLF001

    def _load_newobj_ex(self) -> None:
        if not isinstance(self.stack[-3] if len(self.stack) >= 3 else None, type):
            raise _Refused("NEWOBJ_EX class argument must be a type (allowed globals are "
                           "functions)")
        pickle._Unpickler.load_newobj_ex(self)  # noqa: SLF001

    dispatch[pickle.NEWOBJ[0]] = _load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex
    dispatch[pickle.BUILD[0]] = _load_build
    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.BINSTRING[0]] = _load_binstring
    dispatch[pickle.BINBYTES[0]] = _load_binbytes
    dispatch[pickle.BINBYTES8[0]] = _load_binbytes8
    dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8
    dispatch[pickle.BINUNICODE[0]] = _load_binunicode
    dispatch[pickle.BINUNICODE8[0]] = _load_binunicode8
