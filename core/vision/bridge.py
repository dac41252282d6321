"""Bridging a chain break where the gyro saturated (a fast spin) by a heading search.

When the gyro saturates (``ImuSamples.gyro_saturated``: clipped or held channels) the
IMU-only estimate loses the rotation beyond the range (tens of degrees of yaw in half a
second), and the frames across a fast spin are blurred, so no sequential pair spans it: the
frame graph falls apart into a segment before and one after the spin, tied only by the wrong
IMU factor. Loop closures would tie them again, but they are chosen with the fused
orientations, whose heading after the spin carries the IMU's error (far outside the
loop-candidate window), so none of the chosen candidates matches.

:func:`chain_breaks` finds the breaks: runs of consecutive frame nodes that no accepted
sequential pair spans and that touch a node interval with saturated gyro samples
(:func:`held_intervals`). Where the gyro did not saturate, the IMU bridges a gap of a few
seconds to well under a degree and the ordinary loop selection works. For each break
:func:`search_heading` rotates the segment after it about world z by every ``step_deg``,
selects loop candidates across the break with each hypothesis (:func:`.pairs.loop_pairs`),
matches them unguided (each pair once, whatever the hypothesis), and keeps the heading with
the most matched pairs when it is unambiguous. The matched pairs also give the finer
heading (median over the pairs). The fusion then starts from the rotated estimate with
these loop closures, and the IMU factors across the held samples are released
(``fuse_frame_rotations(..., held=...)``), so the loops set the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .pairs import PairParams, loop_pairs
from .relative import MatchParams, PairRotation, match_pairs


@dataclass(frozen=True)
class BridgeParams:
    """Heading search across a saturated-gyro chain break.

    Attributes:
        step_deg: heading hypotheses every this many degrees about world z. Default 15 (the
            loop-candidate window is 0.6 x the smaller field of view, 27 deg for 60 x 45).
        max_candidates: loop candidates across the break matched per hypothesis at most
            (spread evenly over the candidates). Default 12.
        min_matches: the best hypothesis needs this many matched pairs. Default 3.
        max_breaks: breaks searched at most (time order). Default 4.
    """

    step_deg: float = 15.0
    max_candidates: int = 12
    min_matches: int = 3
    max_breaks: int = 4


@dataclass(frozen=True)
class ChainBreak:
    """A chain break of the frame graph (node indices).

    Attributes:
        last_before: last node before the break (loop partners on this side: ``<=``).
        first_after: first node after the break (partners on that side: ``>=``).
        rotate_from: the heading jump is applied to the nodes from this one on (the node
            after the first saturated interval).
    """

    last_before: int
    first_after: int
    rotate_from: int


@dataclass(frozen=True)
class HeadingBridge:
    """Result of :func:`search_heading`.

    Attributes:
        psi_deg: heading correction of the segment after the break, degrees about world z
            (left-multiplied: ``R <- Rz(psi) R``), refined from the matched pairs.
        loops: the matched loop pairs across the break (frame indices).
        counts: matched pairs per hypothesis ``{hypothesis deg: count}``.
    """

    psi_deg: float
    loops: list[PairRotation]
    counts: dict[float, int]


def held_intervals(node_ts: np.ndarray, imu_ts: np.ndarray,
                   saturated: np.ndarray | None) -> np.ndarray:
    """(K-1,) bool per consecutive node interval: True if a saturated gyro sample (any
    channel of ``saturated`` (N, 3) or (N,)) lies in it or is one of the samples the
    interval's IMU relative rotation is interpolated from (times in seconds, IMU clock)."""
    K = np.asarray(node_ts).shape[0]
    if saturated is None or K < 2:
        return np.zeros(max(K - 1, 0), dtype=bool)
    sat = np.asarray(saturated, dtype=bool)
    sat = sat.any(axis=-1) if sat.ndim == 2 else sat
    imu_ts = np.asarray(imu_ts, dtype=np.float64)
    csum = np.concatenate([[0], np.cumsum(sat)])
    lo = np.clip(np.searchsorted(imu_ts, node_ts[:-1], side="right") - 1, 0, sat.size - 1)
    hi = np.clip(np.searchsorted(imu_ts, node_ts[1:], side="left"), 0, sat.size - 1)
    return (csum[hi + 1] - csum[lo]) > 0


def chain_breaks(seq: list[PairRotation], node_of: np.ndarray, held: np.ndarray
                 ) -> list[ChainBreak]:
    """Breaks of the frame graph: maximal runs of node intervals that no sequential pair in
    ``seq`` spans (``node_of``: node index per frame, -1 none) and that contain, or are next
    to, a saturated interval (``held`` (K-1,) bool). Time order."""
    n_int = held.shape[0]
    cover = np.zeros(n_int, dtype=bool)
    for x in seq:
        a, b = int(node_of[x.i]), int(node_of[x.j])
        if a >= 0 and b >= 0:
            cover[min(a, b):max(a, b)] = True
    out: list[ChainBreak] = []
    k = 0
    while k < n_int:
        if cover[k]:
            k += 1
            continue
        e = k
        while e + 1 < n_int and not cover[e + 1]:
            e += 1
        near = np.flatnonzero(held[max(k - 1, 0):min(e + 2, n_int)])
        if near.size:
            first_held = max(k - 1, 0) + int(near[0])
            out.append(ChainBreak(last_before=k, first_after=e + 1,
                                  rotate_from=min(max(first_held, k), e) + 1))
        k = e + 1
    return out


def rotate_heading(R: np.ndarray, start: int, psi_deg: float) -> np.ndarray:
    """Copy of ``R`` (K, 3, 3) with ``R[start:]`` left-multiplied by a rotation of
    ``psi_deg`` degrees about world z."""
    c, s = math.cos(math.radians(psi_deg)), math.sin(math.radians(psi_deg))
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    out = np.array(R, dtype=np.float64, copy=True)
    out[start:] = Rz @ out[start:]
    return out


def _yaw_offset_deg(R_pred: np.ndarray, R_est: np.ndarray) -> np.ndarray:
    """Rotation about world z (degrees) best taking each ``R_est`` to ``R_pred``."""
    E = R_pred @ np.swapaxes(R_est, 1, 2)
    return np.degrees(np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1]))


def search_heading(R_nodes: np.ndarray, brk: ChainBreak, frames_in: np.ndarray,
                   node_of: np.ndarray, ctx: dict, params: BridgeParams | None = None
                   ) -> HeadingBridge | None:
    """Heading of the segment after ``brk`` from loop closures across it.

    Args:
        R_nodes: (K, 3, 3) body -> world per node (the fused estimate).
        brk: the break; frames_in (K,) the frame index of each node; node_of the inverse.
        ctx: ``features``, ``rays``, ``ts`` (frame times), ``usable`` (per frame),
            ``camera``, ``R_bc`` (camera -> body), ``pairs`` (:class:`PairParams`),
            ``match`` (:class:`MatchParams`), ``seed``.
        params: :class:`BridgeParams`.

    Returns:
        The best hypothesis, or None when no hypothesis matches ``min_matches`` pairs or the
        best is ambiguous (a hypothesis more than 1.5 steps away matched at least half as
        many pairs).
    """
    p = params or BridgeParams()
    pp: PairParams = ctx["pairs"]
    mp: MatchParams = ctx["match"]
    ts_in, use_in = ctx["ts"][frames_in], ctx["usable"][frames_in]
    R_cam = np.tile(np.eye(3), (node_of.shape[0], 1, 1))
    tried: dict[tuple[int, int], PairRotation | None] = {}
    counts: dict[float, int] = {}
    found: dict[float, list[PairRotation]] = {}
    for psi in np.arange(0.0, 360.0, p.step_deg):
        Rb = rotate_heading(R_nodes, brk.rotate_from, float(psi))
        lp = loop_pairs(Rb @ ctx["R_bc"], ts_in, use_in, ctx["camera"], pp)  # node indices
        lp = lp[(lp[:, 0] <= brk.last_before) & (lp[:, 1] >= brk.first_after)] \
            if lp.shape[0] else lp
        if lp.shape[0] > p.max_candidates:
            lp = lp[np.linspace(0, lp.shape[0] - 1, p.max_candidates).round().astype(int)]
        todo = [tuple(x) for x in frames_in[lp].tolist() if tuple(x) not in tried]
        if todo:
            R_cam[frames_in] = Rb @ ctx["R_bc"]
            got = match_pairs(ctx["features"], ctx["rays"], np.array(todo), R_cam, ctx["ts"],
                              ctx["camera"], mp, base_radius_px=math.inf, seed=ctx["seed"])
            res = {(x.i, x.j): x for x in got}
            tried.update({ij: res.get(ij) for ij in todo})
        m = [tried[tuple(x)] for x in frames_in[lp].tolist()]
        found[float(psi)] = [x for x in m if x is not None]
        counts[float(psi)] = len(found[float(psi)])
    best = max(counts, key=lambda a: (counts[a], -min(a, 360.0 - a)))
    n = counts[best]
    far = [c for a, c in counts.items()
           if abs((a - best + 180.0) % 360.0 - 180.0) > 1.5 * p.step_deg]
    if n < p.min_matches or (far and max(far) * 2 >= n):
        return None
    near_best = [a for a in found if abs((a - best + 180.0) % 360.0 - 180.0) <= 1.5 * p.step_deg]
    loops = list({(x.i, x.j): x for a in near_best for x in found[a]}.values())
    # finer heading: each matched pair predicts the node after the break from the one before
    R_bc = ctx["R_bc"]
    Rb = rotate_heading(R_nodes, brk.rotate_from, best)
    i = np.array([node_of[x.i] for x in found[best]])
    j = np.array([node_of[x.j] for x in found[best]])
    M = R_bc @ np.swapaxes(np.stack([x.R for x in found[best]]), 1, 2) @ R_bc.T
    fine = float(np.median(_yaw_offset_deg(Rb[i] @ M, Rb[j])))
    return HeadingBridge(psi_deg=best + fine, loops=loops, counts=counts)
