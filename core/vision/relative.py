"""Relative camera rotation of a frame pair under the rotation-only model.

The rig turns about the camera centre, so a scene point seen along the unit bearing ``b_i``
(camera frame of frame ``i``, from the camera model's ``ray``) is seen along ``b_j = R_ij b_i``
in frame ``j``, with ``R_ij = R_cj^T R_ci`` (``R_c`` camera -> world). No translation, no
depth: two correspondences fix ``R_ij``.

Steps (:func:`pair_rotation`):

1. **Guided matching**: the prior ``R_ij`` (from the IMU estimate) predicts where every
   keypoint of frame ``i`` lands in frame ``j``; only keypoints of ``j`` within
   ``search_radius_px`` of the prediction are candidates (a mask for OpenCV's brute-force
   Hamming matcher), then Lowe's ratio test among them.
2. **RANSAC on rotations**: hypotheses from random 2-point samples in closed form (the
   triads of the two bearings, no SVD; the prior itself is hypothesis 0), inliers within
   ``inlier_px`` (converted to an angle with the focal length).
3. **Refinement**: Kabsch on the inliers, inliers re-selected, Kabsch again.
4. Kept only with ``min_inliers`` inliers, an inlier ratio of ``min_inlier_ratio`` and an RMS
   angular residual below ``max_residual_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .features import FrameFeatures


@dataclass(frozen=True)
class MatchParams:
    """Pair matching and robust estimation settings.

    Attributes:
        ratio: Lowe's ratio test threshold (best / second-best Hamming distance). Default 0.85.
        candidates: keypoints of the second frame nearest to a prediction that compete in
            the ratio test. Default 8.
        max_hamming: matches with a larger descriptor distance are dropped. Default 80.
        inlier_px: RANSAC inlier threshold, pixels (at the camera's focal length). Default 2.0.
        ransac_iters: RANSAC hypotheses (besides the prior). Default 48.
        min_inliers: a pair needs at least this many inliers. Default 15.
        min_inlier_ratio: and this fraction of its matches as inliers. Default 0.25.
        max_residual_deg: and an RMS inlier residual below this, degrees. Default 0.25.
    """

    ratio: float = 0.85
    candidates: int = 8
    max_hamming: int = 80
    inlier_px: float = 2.0
    ransac_iters: int = 48
    min_inliers: int = 15
    min_inlier_ratio: float = 0.25
    max_residual_deg: float = 0.25


@dataclass(frozen=True)
class PairRotation:
    """Measured relative rotation of frames ``i`` and ``j``.

    Attributes:
        i, j: frame indices.
        R: (3, 3) ``R_ij`` with ``b_j = R_ij b_i`` (camera-frame bearings).
        inliers: inlier count.
        matches: matches after the ratio test.
        residual_deg: RMS angular residual of the inliers, degrees.
    """

    i: int
    j: int
    R: np.ndarray
    inliers: int
    matches: int
    residual_deg: float


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Rotation ``R`` minimising ``sum_k w_k |R a_k - b_k|^2``; ``a, b`` (..., N, 3) -> (..., 3, 3).

    Batched over leading axes (SVD of ``C = sum w a b^T``, ``R = V diag(1, 1, det) U^T``).
    """
    if w is None:
        C = np.swapaxes(a, -1, -2) @ b
    else:
        C = np.swapaxes(a * w[..., None], -1, -2) @ b
    U, _, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(C.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)


def _hamming(da: np.ndarray, db: np.ndarray) -> np.ndarray:
    """Hamming distances of 256-bit descriptors viewed as (..., 4) uint64, broadcast."""
    return np.bitwise_count(da ^ db).sum(axis=-1)


def as_words(desc: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 descriptors as (N, 4) uint64 words."""
    return np.ascontiguousarray(desc).view(np.uint64).reshape(-1, 4)


def unguided_matches(fi: FrameFeatures, fj: FrameFeatures, params: MatchParams) -> np.ndarray:
    """Brute-force Hamming matching of all keypoints (OpenCV), ratio test; ``(M, 2)``. For
    pairs whose prior is too poor for guided matching (loop closures before correction)."""
    empty = np.zeros((0, 2), dtype=np.int64)
    if len(fi) == 0 or len(fj) < 2:
        return empty
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(fi.desc, fj.desc, k=2)
    out = [(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in knn
           if len(m) == 2 and m[0].distance <= params.max_hamming
           and m[0].distance < params.ratio * m[1].distance]
    if not out:
        return empty
    a = np.asarray(out)
    o = np.lexsort((a[:, 2], a[:, 1]))
    a = a[o]
    first = np.ones(a.shape[0], bool)
    first[1:] = a[1:, 1] != a[:-1, 1]
    return a[first, :2].astype(np.int64)


def guided_matches(fi: FrameFeatures, fj: FrameFeatures, pred_uv: np.ndarray,
                   radius_px: float, params: MatchParams, tree_j=None,
                   words_i: np.ndarray | None = None,
                   words_j: np.ndarray | None = None) -> np.ndarray:
    """Indices ``(M, 2)`` (into ``fi``, ``fj``) of matches whose keypoint in ``j`` lies within
    ``radius_px`` of the prediction ``pred_uv`` (N_i, 2; NaN = no prediction), ratio-tested
    among the ``params.candidates`` keypoints of ``j`` nearest to the prediction (a KD-tree
    on ``j``'s keypoints: O(N log N) per pair, no N_i x N_j distance matrix); each keypoint
    of ``j`` is used once (the best match wins)."""
    empty = np.zeros((0, 2), dtype=np.int64)
    if len(fi) == 0 or len(fj) < 2:
        return empty
    if tree_j is None:
        tree_j = cKDTree(fj.uv)
    wi = as_words(fi.desc) if words_i is None else words_i
    wj = as_words(fj.desc) if words_j is None else words_j
    ok = np.isfinite(pred_uv).all(axis=1)
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return empty
    k = int(min(params.candidates, len(fj)))
    dist, nb = tree_j.query(pred_uv[rows], k=k, distance_upper_bound=radius_px)
    valid = nb < len(fj)  # missing neighbours are reported as index len(fj)
    nbc = np.where(valid, nb, 0)
    ham = _hamming(wi[rows][:, None, :], wj[nbc])  # (n, k)
    ham = np.where(valid, ham, 10_000)
    order = np.argsort(ham, axis=1)
    best = np.take_along_axis(ham, order[:, :1], 1)[:, 0]
    second = np.take_along_axis(ham, order[:, 1:2], 1)[:, 0] if k > 1 else \
        np.full(rows.size, 10_000)
    keep = (best <= params.max_hamming) & (best < params.ratio * second)
    if not keep.any():
        return empty
    jj = np.take_along_axis(nbc, order[:, :1], 1)[:, 0][keep]
    ii = rows[keep]
    bb = best[keep]
    # one match per keypoint of j: the smallest descriptor distance wins
    o = np.lexsort((bb, jj))
    jj, ii = jj[o], ii[o]
    first = np.ones(jj.size, bool)
    first[1:] = jj[1:] != jj[:-1]
    return np.stack([ii[first], jj[first]], -1).astype(np.int64)


def _triads(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3) (columns) from two unit vectors: the bisector, the
    normal of their plane and the third axis (symmetric in the two vectors)."""
    e1 = x1 + x2
    e1 /= np.maximum(np.linalg.norm(e1, axis=-1, keepdims=True), 1e-12)
    e2 = np.cross(x1, x2)
    e2 /= np.maximum(np.linalg.norm(e2, axis=-1, keepdims=True), 1e-12)
    e3 = np.cross(e1, e2)
    return np.stack([e1, e2, e3], axis=-1)


def two_point_rotations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotations (H, 3, 3) with ``R a_k ~ b_k`` from bearing pairs ``a, b`` (H, 2, 3): the
    triad of ``b`` times the transposed triad of ``a`` (closed form; exact for noise-free
    pairs, no SVD: the RANSAC hypotheses)."""
    Ta = _triads(a[:, 0], a[:, 1])
    Tb = _triads(b[:, 0], b[:, 1])
    return Tb @ np.swapaxes(Ta, 1, 2)


def robust_rotation(a: np.ndarray, b: np.ndarray, R_prior: np.ndarray, thr_rad: float,
                    iters: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC + refinement of ``b ~ R a`` (unit bearings (M, 3)); returns ``(R, inlier mask)``."""
    M = a.shape[0]
    hyps = [R_prior[None]]
    if M >= 2 and iters > 0:
        s = rng.integers(0, M, size=(iters, 2))
        s = s[s[:, 0] != s[:, 1]]
        if s.shape[0]:
            hyps.append(two_point_rotations(a[s], b[s]))
    H = np.concatenate(hyps, axis=0)  # (h, 3, 3)
    Ha = H @ a.T  # (h, 3, M)
    err2 = 2.0 - 2.0 * np.einsum("him,mi->hm", Ha, b)  # chord^2 ~ angle^2 (unit vectors)
    thr2 = thr_rad * thr_rad
    counts = np.sum(err2 <= thr2, axis=1)
    best = int(np.argmax(counts))
    inl = err2[best] <= thr2
    R = H[best]
    for _ in range(2):
        if inl.sum() < 3:
            break
        R = kabsch(a[inl], b[inl])
        e2 = np.sum((a @ R.T - b) ** 2, axis=-1)
        inl = e2 <= thr2
    return R, inl


class FrameCache:
    """Lazily built per-frame KD-trees of keypoint positions and descriptor words."""

    def __init__(self) -> None:
        self._trees: dict[int, cKDTree] = {}
        self._words: dict[int, np.ndarray] = {}

    def tree(self, k: int, f: FrameFeatures) -> cKDTree:
        t = self._trees.get(k)
        if t is None:
            t = self._trees[k] = cKDTree(f.uv)
        return t

    def words(self, k: int, f: FrameFeatures) -> np.ndarray:
        w = self._words.get(k)
        if w is None:
            w = self._words[k] = as_words(f.desc)
        return w


def pair_rotation(i: int, j: int, fi: FrameFeatures, fj: FrameFeatures, rays_i: np.ndarray,
                  rays_j: np.ndarray, R_prior: np.ndarray, camera, radius_px: float | None,
                  params: MatchParams, rng: np.random.Generator,
                  focal_px: float, cache: FrameCache | None = None) -> PairRotation | None:
    """Relative rotation ``R_ij`` (``b_j = R_ij b_i``) of a frame pair, or None if it fails the
    acceptance tests.

    Args:
        i, j: frame indices (recorded in the result).
        fi, fj: their features; ``rays_i``, ``rays_j`` (N, 3) the unit camera-frame bearings of
            their keypoints (``camera.ray(u, v)``).
        R_prior: (3, 3) predicted ``R_ij`` (from the orientation estimate).
        camera: the camera model (``project``) predicting keypoint positions in ``j``.
        radius_px: search radius around the prediction, pixels (None or inf: unguided).
        params: :class:`MatchParams`.
        rng: random generator of the RANSAC samples.
        focal_px: pixels per radian near the image centre (thresholds in pixels -> angles).
        cache: per-frame KD-trees and descriptor words (built on demand if None).
    """
    u, v, front = camera.project(rays_i @ R_prior.T)
    pred = np.stack([u, v], -1)
    pred[~front] = np.nan
    if radius_px is None or not np.isfinite(radius_px):
        m = unguided_matches(fi, fj, params)
    elif cache is None:
        m = guided_matches(fi, fj, pred, radius_px, params)
    else:
        m = guided_matches(fi, fj, pred, radius_px, params, tree_j=cache.tree(j, fj),
                           words_i=cache.words(i, fi), words_j=cache.words(j, fj))
    if m.shape[0] < params.min_inliers:
        return None
    a = rays_i[m[:, 0]]
    b = rays_j[m[:, 1]]
    thr = params.inlier_px / focal_px
    R, inl = robust_rotation(a, b, R_prior, thr, params.ransac_iters, rng)
    n_in = int(inl.sum())
    if n_in < params.min_inliers or n_in < params.min_inlier_ratio * m.shape[0]:
        return None
    e = np.linalg.norm(a[inl] @ R.T - b[inl], axis=-1)
    rms = float(np.degrees(np.sqrt(np.mean(e * e))))
    if rms > params.max_residual_deg:
        return None
    return PairRotation(i=int(i), j=int(j), R=R, inliers=n_in, matches=int(m.shape[0]),
                        residual_deg=rms)


def focal_px(camera) -> float:
    """Pixels per radian at the image centre (horizontal) of a camera model."""
    if hasattr(camera, "fx"):
        return float(camera.fx)
    return float(camera.px_per_rad_x)


def frame_rays(features, camera) -> list[np.ndarray]:
    """Unit camera-frame bearings (N, 3) of every frame's keypoints."""
    return [camera.ray(f.uv[:, 0], f.uv[:, 1]) if len(f) else np.zeros((0, 3))
            for f in features.frames]


def match_pairs(features, rays: list[np.ndarray], ij: np.ndarray, R_cam: np.ndarray,
                ts: np.ndarray, camera, params: MatchParams | None = None,
                base_radius_px: float = 12.0, radius_px_per_s: float = 4.0,
                max_radius_px: float | None = None, seed: int = 0,
                progress=None, retry_unguided: bool = True) -> list[PairRotation]:
    """Estimate :class:`PairRotation` for every pair ``ij`` (P, 2) that passes.

    The prior of pair ``(i, j)`` is ``R_cam[j]^T R_cam[i]`` (camera -> world rotations from
    the current estimate); the search radius is ``base_radius_px + radius_px_per_s |t_j -
    t_i|`` pixels (the estimate's drift grows with the time between the frames), capped at
    ``max_radius_px`` (default: half the image width). With ``retry_unguided``, a
    consecutive pair that fails guided matching is matched once more without the prior (the
    IMU prior is wrong where the gyro saturated).
    """
    p = params or MatchParams()
    rng = np.random.default_rng(seed)
    f = focal_px(camera)
    cap = 0.5 * camera.width if max_radius_px is None else max_radius_px
    out: list[PairRotation] = []
    cache = FrameCache()
    P = ij.shape[0]
    for n, (i, j) in enumerate(ij.tolist()):
        R_prior = R_cam[j].T @ R_cam[i]
        radius = min(cap, base_radius_px + radius_px_per_s * abs(ts[j] - ts[i]))
        r = pair_rotation(i, j, features.frames[i], features.frames[j], rays[i], rays[j],
                          R_prior, camera, radius, p, rng, f, cache)
        if r is None and retry_unguided and j - i == 1 and np.isfinite(radius):
            # the prior may be wrong (gyro saturation, a jolt): match without it
            r = pair_rotation(i, j, features.frames[i], features.frames[j], rays[i], rays[j],
                              R_prior, camera, None, p, rng, f, cache)
        if r is not None:
            out.append(r)
        if progress is not None and n % 64 == 63:
            progress((n + 1) / P)
    return out
