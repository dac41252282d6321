"""Size limits of the restricted unpickler and the input-file size limit from the environment."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from core.errors import DataError

#: Environment variable overriding the default input-file size limit (bytes).
MAX_FILE_BYTES_ENV = "IMU_PANORAMA_MAX_FILE_BYTES"
#: Default largest input file read, in bytes (2 GiB).
DEFAULT_MAX_FILE_BYTES = 2 * 1024**3
#: Deepest container nesting accepted in a pickle (the course files use depth 2).
MAX_NESTING = 64
#: Largest number of array dimensions accepted.
MAX_NDIM = 32
#: numpy dtype kinds an array may have: bool, signed, unsigned, float, complex, bytes, str.
ALLOWED_DTYPE_KINDS = frozenset("biufcSU")
#: Byte strings at least this long are read lazily, when (and if) their array is built.
LAZY_PAYLOAD_BYTES = 1 << 20
#: Most pickle opcodes in one file (data files of arrays use a few hundred).
MAX_OPCODES = 4_000_000

#: ``check_array(key, shape, dtype)``: raise (e.g. SizeLimitError) to refuse an array before
#: its data is read; ``key`` is its dict key (str) or None.
ArrayCheck = Callable[[str | None, tuple[int, ...], np.dtype[Any]], None]


def env_limit(name: str, default: int) -> int:
    """A positive integer limit from environment variable ``name``, else ``default``.

    Raises DataError (source = the variable) when the variable is set but is not a positive
    integer (underscores allowed, e.g. ``4_000_000_000``).
    """
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return default
    try:
        value = int(raw.strip().replace("_", ""))
    except ValueError:
        value = 0
    if value <= 0:
        raise DataError(f"${name}", f"{raw!r} is not a positive integer")
    return value


def max_file_bytes() -> int:
    """The input-file size limit in bytes: ``$IMU_PANORAMA_MAX_FILE_BYTES`` or 2 GiB."""
    return env_limit(MAX_FILE_BYTES_ENV, DEFAULT_MAX_FILE_BYTES)
