"""Pixel regions of a panorama: footprint boxes and the batch overwrite plan.

Shared by the stitcher (:mod:`core.panorama.stitcher`, which writes boxes) and the visibility
planner (:mod:`core.panorama.visibility`, which decides which boxes a frame still has to write);
both import this module and not each other. Rows and columns are panorama pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """A footprint box of panorama pixels: rows ``[r0, r1)``, columns ``[c0, c1)``."""

    r0: int
    r1: int
    c0: int
    c1: int


@dataclass(frozen=True)
class OverwritePlan:
    """Per panorama cell, the last frame of a batch that samples the whole cell.

    Attributes:
        cell: cell size, panorama pixels (cell ``(i, j)`` = rows ``[i c, (i+1) c)``, columns
            ``[j c, (j+1) c)``, clipped to the panorama).
        last_full: ``(ceil(H / c), ceil(W / c))`` int32, index into the batch's frame sequence
            of the last frame covering the cell completely, -1 if none does.
        merge_px: two consecutive cell rows of a frame's region are written with one remap if
            that adds fewer than this many pixels (a cv2 call costs about as much as ~2000 px).
    """

    cell: int
    last_full: np.ndarray
    merge_px: int = 2048

    def regions(self, k: int, box: Box) -> list[Box]:
        """The parts of ``box`` (panorama pixels, within the panorama) that frame ``k`` of the
        batch must still write: cells no later frame covers completely. Consecutive cell rows
        are merged into one box when that adds fewer than ``merge_px`` pixels. Empty if every
        pixel of ``box`` is repainted later."""
        c = self.cell
        i0, i1 = box.r0 // c, (box.r1 - 1) // c + 1
        j0, j1 = box.c0 // c, (box.c1 - 1) // c + 1
        need = self.last_full[i0:i1, j0:j1] <= k
        rows = np.flatnonzero(need.any(axis=1))
        if rows.size == 0:
            return []
        sub = need[rows]
        first = sub.argmax(axis=1)
        last = sub.shape[1] - sub[:, ::-1].argmax(axis=1)
        out: list[list[int]] = []
        for i, a, b in zip(rows.tolist(), first.tolist(), last.tolist(), strict=True):
            r0, r1 = max(box.r0, (i0 + i) * c), min(box.r1, (i0 + i + 1) * c)
            c0, c1 = max(box.c0, (j0 + a) * c), min(box.c1, (j0 + b) * c)
            if out and out[-1][1] == r0:
                p = out[-1]
                m0, m1 = min(p[2], c0), max(p[3], c1)
                extra = (r1 - p[0]) * (m1 - m0) - (p[1] - p[0]) * (p[3] - p[2]) \
                    - (r1 - r0) * (c1 - c0)
                if extra < self.merge_px:
                    out[-1] = [p[0], r1, m0, m1]
                    continue
            out.append([r0, r1, c0, c1])
        return [Box(*o) for o in out]
