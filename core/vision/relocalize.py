"""Re-connecting the frame chain across breaks (a gyro-saturating spin, a blank stretch).

Sequential pairs link frames only while the camera sees texture; where it does not (motion
blur of a fast spin, a dark or defocused stretch) the chain breaks into components and only
the IMU bridges the gap. Where the gyro saturated, that bridge can be off by tens of degrees,
far beyond what IMU-guided loop selection (which trusts the predicted optical axes) can see.

:func:`chain_components` finds the components of the sequential-pair graph;
:func:`cross_component_pairs` matches a few keyframes of each later component against
keyframes of the earlier ones *without* the orientation prior (unguided ORB matching and the
rotation-only RANSAC of :mod:`.relative`); :func:`align_components` rotates every node from a
component's start on by the correction its best cross pair implies (a world-frame rotation),
so the Gauss-Newton averaging starts inside its basin.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .relative import MatchParams, PairRotation, focal_px, pair_rotation


def chain_components(n_frames: int, usable: np.ndarray, pairs: list[PairRotation],
                     min_size: int = 5) -> list[np.ndarray]:
    """Components (frame index arrays, in time order of their first frame) of the graph of
    usable frames linked by ``pairs``; components smaller than ``min_size`` are dropped."""
    if not pairs:
        return []
    i = np.array([p.i for p in pairs])
    j = np.array([p.j for p in pairs])
    g = coo_matrix((np.ones(i.size), (i, j)), shape=(n_frames, n_frames))
    _, lab = connected_components(g, directed=False)
    out = []
    for c in np.unique(lab[usable]):
        idx = np.flatnonzero((lab == c) & usable)
        if idx.size >= min_size:
            out.append(idx)
    out.sort(key=lambda a: int(a[0]))
    return out


def cross_component_pairs(components: list[np.ndarray], features, rays: list[np.ndarray],
                          camera, params: MatchParams, keyframes: int = 4,
                          candidates: int = 24, max_components: int = 8,
                          seed: int = 0) -> list[PairRotation]:
    """Unguided pairs between ``keyframes`` evenly spread frames of each later component and
    up to ``candidates`` evenly spread frames of all earlier components (bounded work:
    ``max_components * keyframes * candidates`` matchings at most)."""
    rng = np.random.default_rng(seed)
    f = focal_px(camera)
    out: list[PairRotation] = []
    eye = np.eye(3)
    for c in range(1, min(len(components), max_components + 1)):
        comp = components[c]
        before = np.concatenate(components[:c])
        ks = comp[np.linspace(0, comp.size - 1, min(keyframes, comp.size)).astype(int)]
        cs = before[np.linspace(0, before.size - 1, min(candidates, before.size)).astype(int)]
        for a in np.unique(cs):
            for b in np.unique(ks):
                r = pair_rotation(int(a), int(b), features.frames[a], features.frames[b],
                                  rays[a], rays[b], eye, camera, None, params, rng, f)
                if r is not None:
                    out.append(r)
    return out


def align_components(R: np.ndarray, node_of_frame: np.ndarray, components: list[np.ndarray],
                     cross: list[PairRotation], R_body_cam: np.ndarray,
                     min_correction_deg: float = 1.0) -> tuple[np.ndarray, int]:
    """Rotate every node from the gap before each later component on by the world-frame
    correction implied by the component's best cross pair (most inliers) to an earlier,
    already aligned component (the IMU bridge's error carries forward to the end; later
    components add their own corrections). Returns ``(R, corrected)``."""
    R = R.copy()
    comp_of = np.full(node_of_frame.shape[0], -1)
    for c, idx in enumerate(components):
        comp_of[idx] = c
    corrected = 0
    for c in range(1, len(components)):
        best = None
        for p in cross:
            ca, cb = comp_of[p.i], comp_of[p.j]
            if cb == c and 0 <= ca < c and (best is None or p.inliers > best.inliers):
                best = p
        if best is None:
            continue
        na, nb = node_of_frame[best.i], node_of_frame[best.j]
        if na < 0 or nb < 0:
            continue
        M = R_body_cam @ best.R.T @ R_body_cam.T  # body relative R_a^T R_b
        W = R[na] @ M @ R[nb].T  # world-frame correction taking R_b to R_a M
        ang = np.degrees(np.arccos(np.clip((np.trace(W) - 1.0) / 2.0, -1.0, 1.0)))
        if ang < min_correction_deg:
            continue
        start = node_of_frame[components[c][0]]
        # the gap before the component is the IMU bridge: correct from just after the last
        # node of the previous component on
        prev_last = node_of_frame[components[c - 1][-1]]
        first = int(prev_last) + 1 if 0 <= prev_last < start else int(start)
        R[first:] = W @ R[first:]
        corrected += 1
    return R, corrected
