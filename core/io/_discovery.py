"""Finding course sets (IMU / VICON / camera files sharing a number) under a folder."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from core.errors import DataError

# ----------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class CourseSet:
    """One dataset found on disk.

    Attributes:
        name: the set number as text for the course layout (``"1"`` for ``imuRaw1.p``), the
            file stem for a BROAD trial (``"01_undisturbed_slow_rotation_A"``).
        imu: IMU file (course ``.p`` / ``.npz``, or the BROAD ``.mat``).
        vicon: matching ``viconRotN`` file, or None.
        cam: matching ``camN`` file, or None.
    """

    name: str
    imu: Path
    vicon: Path | None = None
    cam: Path | None = None

    @property
    def is_broad(self) -> bool:
        """True for a BROAD ``.mat`` trial (load with :func:`load_broad`)."""
        return self.imu.suffix.lower() == ".mat"


_SET_PATTERNS = {
    "imu": re.compile(r"^imuRaw(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
    "vicon": re.compile(r"^viconRot(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
    "cam": re.compile(r"^cam(\d+)\.(p|pkl|pickle|npz)$", re.IGNORECASE),
}


def find_course_sets(root: str | os.PathLike[str]) -> list[CourseSet]:
    """Find the datasets under ``root``.

    Course layout: ``root/imu/imuRawN.p``, ``root/vicon/viconRotN.p``, ``root/cam/camN.p``
    (``.npz`` / ``.pkl`` also accepted, files directly in ``root`` too), matched by N; a set
    needs its IMU file. BROAD: every ``root/*.mat`` is a set with ``imu`` = that file.

    Returns:
        Course sets sorted by N, then BROAD trials sorted by name; empty if none is found.

    Raises:
        DataError: ``root`` is not a directory.
    """
    base = Path(root)
    if not base.is_dir():
        raise DataError(os.fspath(base), "not a directory")
    found: dict[str, dict[int, Path]] = {k: {} for k in _SET_PATTERNS}
    for folder in (base, base / "imu", base / "vicon", base / "cam"):
        if not folder.is_dir():
            continue
        for entry in sorted(folder.iterdir()):
            if not entry.is_file():
                continue
            for kind, pattern in _SET_PATTERNS.items():
                match = pattern.match(entry.name)
                if match:
                    found[kind].setdefault(int(match.group(1)), entry)
    sets = [
        CourseSet(name=str(n), imu=found["imu"][n], vicon=found["vicon"].get(n),
                  cam=found["cam"].get(n))
        for n in sorted(found["imu"])
    ]
    broad = sorted(p for p in base.iterdir() if p.is_file() and p.suffix.lower() == ".mat")
    sets.extend(CourseSet(name=p.stem, imu=p) for p in broad)
    return sets
