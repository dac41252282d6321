"""``core.vision.bridge`` (chain breaks where the gyro saturated) and the released IMU factors
of ``fuse_frame_rotations(..., held=...)``; small synthetic graphs, no images. The whole
heading search on rendered frames is tested in test_vision_robustness.py."""

from __future__ import annotations

import math

import numpy as np

from core.vision.bridge import chain_breaks, held_intervals, rotate_heading
from core.vision.fusion import FusionParams, fuse_frame_rotations
from core.vision.relative import PairRotation


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pair(i: int, j: int, R: np.ndarray) -> PairRotation:
    # b_j = R_ij b_i with R_ij = R_j^T R_i (camera = body here)
    return PairRotation(i=i, j=j, R=R[j].T @ R[i], inliers=100, matches=120,
                        residual_deg=0.05)


def _heading_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    E = Ra @ np.swapaxes(Rb, 1, 2)
    return np.abs(np.degrees(np.arctan2(E[:, 1, 0] - E[:, 0, 1], E[:, 0, 0] + E[:, 1, 1])))


def test_held_intervals_mark_the_intervals_whose_imu_rotation_uses_a_saturated_sample():
    node_ts = np.array([0.0, 1.0, 2.0, 3.0])
    imu_ts = np.round(np.arange(0.0, 3.0001, 0.1), 6)
    sat = np.zeros((imu_ts.size, 3), bool)
    sat[15, 2] = True  # t = 1.5
    assert held_intervals(node_ts, imu_ts, sat).tolist() == [False, True, False]
    sat[:] = False
    sat[20, 0] = True  # exactly at the node time 2.0: both neighbours use it
    assert held_intervals(node_ts, imu_ts, sat).tolist() == [False, True, True]
    assert not held_intervals(node_ts, imu_ts, None).any()


def test_chain_breaks_only_where_unspanned_and_saturated():
    K = 10
    R = np.tile(np.eye(3), (K, 1, 1))
    node_of = np.arange(K)
    seq = [_pair(k, k + 1, R) for k in range(K - 1) if k != 4]
    held = np.zeros(K - 1, bool)
    assert chain_breaks(seq, node_of, held) == []  # a gap without saturation: the IMU bridges
    held[4] = True
    (b,) = chain_breaks(seq, node_of, held)
    assert (b.last_before, b.first_after, b.rotate_from) == (4, 5, 5)
    held[:] = False
    held[7] = True  # saturated but spanned by a pair: vision bridges it, no search
    assert chain_breaks(seq, node_of, held) == []


def test_released_imu_factors_let_loop_closures_set_the_heading_after_a_spin():
    """A 40-deg heading error in the IMU across a 'spin' between nodes 9 and 10, no pair
    across it except loop closures: with the interval marked held the loops fix the heading
    (within 0.1 deg), without it the wrong IMU factor keeps most of the error."""
    K, jump = 20, 40.0
    ts = np.arange(K) * 0.1
    truth = np.stack([_rz(10.0 * k) for k in range(K)])
    R_imu = rotate_heading(truth, 10, -jump)
    node_of = np.arange(K)
    seq = [_pair(k, k + 1, truth) for k in range(K - 1) if k != 9]
    loops = [_pair(i, j, truth) for i, j in ((2, 12), (4, 15), (6, 17), (8, 19))]
    held = np.zeros(K - 1, bool)
    held[9] = True
    R0 = rotate_heading(R_imu, 10, jump - 3.0)  # the search's start: 3 deg off
    p = FusionParams()
    fr = fuse_frame_rotations(R0, ts, R_imu, seq + loops, node_of, np.eye(3), p, held=held)
    assert _heading_err_deg(fr.R, truth).max() < 0.1
    fr0 = fuse_frame_rotations(R0, ts, R_imu, seq + loops, node_of, np.eye(3), p)
    assert _heading_err_deg(fr0.R, truth)[10:].max() > 5.0
