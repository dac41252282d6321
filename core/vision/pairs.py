"""Which frame pairs to match, guided by the current orientation estimate.

* **Sequential pairs**: each usable frame with the usable frames ``steps`` positions later
  (default 1, 4 and 12), if their predicted optical axes are within ``max_axis_angle_deg``.
* **Loop closures**: pairs far apart in time (``>= min_loop_gap_s``) whose predicted optical
  axes are close (the rig looks at the same place again). Candidates come from a KD-tree on
  the unit optical axes (``k`` nearest within a chord radius: O(K log K), never all pairs),
  at most ``max_loops_per_frame`` per frame, picked closest-first and spaced at least
  ``loop_spacing_s`` apart in time, and only every ``loop_stride``-th frame asks for loops.

Every pair is returned once as ``(i, j)`` with ``i < j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class PairParams:
    """Pair selection settings.

    Attributes:
        steps: sequential index offsets. Default (1, 4, 12) (longer spans tie the chain
            together: less drift than (1, 2, 5) on the webcam rig, see docs/vision.md).
        max_axis_angle_deg: a pair needs optical axes closer than this (predicted overlap),
            degrees; as a fraction of the camera's smaller field of view when
            ``axis_angle_fov_fraction`` is set. Default None -> fraction used.
        axis_angle_fov_fraction: the overlap limit as a fraction of min(hfov, vfov). Default 0.6.
        min_loop_gap_s: loop-closure partners are at least this far apart in time. Default 3.
        max_loops_per_frame: loop candidates per frame at most. Default 4.
        loop_spacing_s: loop candidates of one frame are at least this far apart. Default 1.5.
        loop_stride: only every n-th usable frame looks for loops. Default 2.
        knn: neighbours queried per frame in the KD-tree. Default 48.
    """

    steps: tuple[int, ...] = (1, 4, 12)
    max_axis_angle_deg: float | None = None
    axis_angle_fov_fraction: float = 0.6
    min_loop_gap_s: float = 3.0
    max_loops_per_frame: int = 4
    loop_spacing_s: float = 1.5
    loop_stride: int = 2
    knn: int = 48


@dataclass(frozen=True)
class PairSet:
    """Selected pairs.

    Attributes:
        ij: (P, 2) int frame indices, ``i < j``.
        loop: (P,) bool, True for loop-closure pairs.
    """

    ij: np.ndarray
    loop: np.ndarray

    def __len__(self) -> int:
        return int(self.ij.shape[0])


def optical_axes(R_cam: np.ndarray) -> np.ndarray:
    """World direction (K, 3) of each camera's optical axis (camera +x), from camera -> world
    rotations (K, 3, 3)."""
    return np.asarray(R_cam)[:, :, 0]


def axis_limit_deg(camera, params: PairParams) -> float:
    """The overlap limit on the angle between optical axes, degrees."""
    if params.max_axis_angle_deg is not None:
        return float(params.max_axis_angle_deg)
    return params.axis_angle_fov_fraction * min(camera.hfov_deg, camera.vfov_deg)


def sequential_pairs(R_cam: np.ndarray, usable: np.ndarray, camera,
                     params: PairParams) -> np.ndarray:
    """(P, 2) sequential pairs ``(k, k + s)`` among usable frames with overlapping views."""
    K = R_cam.shape[0]
    axes = optical_axes(R_cam)
    cos_lim = np.cos(np.radians(axis_limit_deg(camera, params)))
    idx = np.flatnonzero(usable)
    out = []
    for s in params.steps:
        if s <= 0 or idx.size <= s:
            continue
        i, j = idx[:-s], idx[s:]
        ok = np.sum(axes[i] * axes[j], axis=1) >= cos_lim
        out.append(np.stack([i[ok], j[ok]], -1))
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    ij = np.unique(np.concatenate(out), axis=0)
    return ij[ij[:, 1] < K]


def loop_pairs(R_cam: np.ndarray, ts: np.ndarray, usable: np.ndarray, camera,
               params: PairParams) -> np.ndarray:
    """(P, 2) loop-closure candidates (see the module docstring), ``i < j``."""
    idx = np.flatnonzero(usable)
    if idx.size < 2 or params.max_loops_per_frame <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    axes = optical_axes(R_cam)[idx]
    ts = np.asarray(ts, dtype=np.float64)[idx]
    lim = np.radians(axis_limit_deg(camera, params))
    chord = 2.0 * np.sin(lim / 2.0)
    tree = cKDTree(axes)
    k = int(min(params.knn, idx.size))
    queries = np.arange(0, idx.size, max(1, params.loop_stride))
    dist, nb = tree.query(axes[queries], k=k, distance_upper_bound=chord)
    dist = np.atleast_2d(dist)
    nb = np.atleast_2d(nb)
    pairs = set()
    for row, q in enumerate(queries):
        chosen: list[float] = []
        for d, n in zip(dist[row], nb[row], strict=True):  # closest first
            if not np.isfinite(d) or n >= idx.size:
                break
            dt = abs(ts[n] - ts[q])
            if dt < params.min_loop_gap_s:
                continue
            if any(abs(ts[n] - c) < params.loop_spacing_s for c in chosen):
                continue
            chosen.append(ts[n])
            a, b = (q, int(n)) if q < n else (int(n), q)
            pairs.add((int(idx[a]), int(idx[b])))
            if len(chosen) >= params.max_loops_per_frame:
                break
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return np.array(sorted(pairs), dtype=np.int64)


def select_pairs(R_cam: np.ndarray, ts: np.ndarray, usable: np.ndarray, camera,
                 params: PairParams | None = None, loops: bool = True) -> PairSet:
    """Sequential pairs plus (optionally) loop closures from predicted camera -> world
    rotations ``R_cam`` (K, 3, 3) at the frame times ``ts`` (K,) seconds."""
    p = params or PairParams()
    seq = sequential_pairs(R_cam, usable, camera, p)
    lp = loop_pairs(R_cam, ts, usable, camera, p) if loops else np.zeros((0, 2), np.int64)
    if lp.shape[0]:
        # drop loop candidates that are also sequential pairs
        seq_keys = set(map(tuple, seq.tolist()))
        lp = np.array([x for x in lp.tolist() if tuple(x) not in seq_keys],
                      dtype=np.int64).reshape(-1, 2)
    ij = np.concatenate([seq, lp]).astype(np.int64)
    loop = np.concatenate([np.zeros(seq.shape[0], bool), np.ones(lp.shape[0], bool)])
    return PairSet(ij=ij, loop=loop)
