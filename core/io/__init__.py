"""Loaders with validation for every input the project reads, and safe output writing.

Inputs (see ``docs/inputs.md`` for the full rules):

* IMU (:func:`load_imu` -> :class:`core.data.RawImu`): a ``(7, N)`` float array (row 0 unix
  time in s, rows 1-6 raw 10-bit ADC counts) or a dict ``{'vals': (6, N), 'ts': (1, N)}``; in a
  pickle (``.p``), an ``.npz`` with the same keys (or one ``(7, N)`` array under ``data``) or a
  ``.npy`` holding the ``(7, N)`` array.
* VICON (:func:`load_vicon` -> :class:`core.data.Vicon`): dict ``rots`` ``(3, 3, M)``
  body -> world and ``ts`` ``(1, M)``; NaN or non-rotation frames are dropped and counted.
* Camera (:func:`load_camera` -> :class:`core.data.Camera`): dict ``cam`` uint8
  ``(H, W, 3, K)`` and ``ts`` ``(1, K)``; frames are a zero-copy ``(K, H, W, 3)`` view.
* BROAD trials (:func:`load_broad` -> :class:`core.data.BroadTrial`): MATLAB v5 ``.mat``.

The file type is decided by content (zip -> npz, ``\\x93NUMPY`` -> npy, MATLAB header -> mat,
anything else is tried as a pickle), never by trusting the suffix. Pickles go through
:mod:`core.safe_pickle`. Every failure is a :class:`core.errors.DataError` (or its subclass
:class:`core.errors.SizeLimitError`) whose one-line message names the file and the problem.

Outputs are written atomically (:func:`atomic_write_bytes`) and never overwrite without
``force``.

Layout (a package whose ``__init__`` re-exports every name; import from ``core.io``):
``_limits`` size limits and tolerances, ``_files`` reading files by content, ``_checks`` the
shared validation, ``_course`` the course loaders, ``_broad`` BROAD trials and
:func:`load_imu_any`, ``_outputs`` atomic writes and trajectories, ``_discovery`` course sets.
"""

from core.io._broad import is_broad, load_broad, load_imu_any
from core.io._course import _camera_from_object, load_camera, load_imu, load_vicon
from core.io._discovery import CourseSet, find_course_sets
from core.io._files import file_kind
from core.io._limits import (
    BROAD_GRAVITY,
    DEFAULT_MAX_CAMERA_FRAMES,
    DEFAULT_MAX_IMU_SAMPLES,
    MAX_ABS_TIME,
    MAX_CAMERA_FRAMES_ENV,
    MAX_IMU_SAMPLES_ENV,
    MAX_NPZ_MEMBERS,
    ROTATION_TOLERANCE,
    UNIT_NORM_TOLERANCE,
    Limits,
)
from core.io._outputs import atomic_write_bytes, load_trajectory, save_trajectory
from core.safe_pickle import DEFAULT_MAX_FILE_BYTES, MAX_FILE_BYTES_ENV

__all__ = [
    "BROAD_GRAVITY",
    "DEFAULT_MAX_CAMERA_FRAMES",
    "DEFAULT_MAX_FILE_BYTES",
    "DEFAULT_MAX_IMU_SAMPLES",
    "MAX_ABS_TIME",
    "MAX_CAMERA_FRAMES_ENV",
    "MAX_FILE_BYTES_ENV",
    "MAX_IMU_SAMPLES_ENV",
    "MAX_NPZ_MEMBERS",
    "ROTATION_TOLERANCE",
    "UNIT_NORM_TOLERANCE",
    "CourseSet",
    "Limits",
    "_camera_from_object",
    "atomic_write_bytes",
    "file_kind",
    "find_course_sets",
    "is_broad",
    "load_broad",
    "load_camera",
    "load_imu",
    "load_imu_any",
    "load_trajectory",
    "load_vicon",
    "save_trajectory",
]
