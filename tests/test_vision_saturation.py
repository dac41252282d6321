"""IMU factors over saturated gyro samples in the frame graph (``core.vision.refine``'s
``_saturated_gap_scale`` and ``fuse_frame_rotations(..., imu_scale=...)``): small synthetic
graphs, no images. The whole path on rendered frames (a saturating spin bridged) is in
test_vision_refine.py and test_vision_robustness.py."""

from __future__ import annotations

import math

import numpy as np

from core.data import ImuSamples
from core.vision.fusion import FusionParams, fuse_frame_rotations
from core.vision.refine import _saturated_gap_scale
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


def test_saturated_gap_scale_marks_only_the_gaps_with_saturated_samples():
    ts = np.round(np.arange(0.0, 3.0001, 0.1), 6)
    sat = np.zeros((ts.size, 3), bool)
    sat[15, 2] = True  # t = 1.5 s
    s = ImuSamples(source="test", ts=ts, gyro=np.zeros((ts.size, 3)),
                   acc=np.tile([0.0, 0.0, 1.0], (ts.size, 1)), gyro_saturated=sat)
    scale = _saturated_gap_scale(s, np.array([0.0, 1.0, 2.0, 3.0]), 1e-4)
    assert scale.tolist() == [1.0, 1e-4, 1.0]
    s0 = ImuSamples(source="test", ts=ts, gyro=s.gyro, acc=s.acc, gyro_saturated=None)
    assert _saturated_gap_scale(s0, np.array([0.0, 1.0, 2.0, 3.0]), 1e-4).tolist() == [1.0] * 3


def test_down_weighted_imu_factor_lets_loop_closures_set_the_heading_after_a_spin():
    """A 40-deg heading error in the IMU across a 'spin' between nodes 9 and 10, no pair
    across it except four loop closures, started 3 deg from the truth (as after the
    re-alignment): with that IMU factor at 1e-4 of its weight the loops fix the heading
    (within 0.1 deg); at full weight the wrong IMU factor keeps most of the error."""
    K, jump = 20, 40.0
    ts = np.arange(K) * 0.1
    truth = np.stack([_rz(10.0 * k) for k in range(K)])
    R_imu = truth.copy()
    R_imu[10:] = _rz(-jump) @ R_imu[10:]
    node_of = np.arange(K)
    seq = [_pair(k, k + 1, truth) for k in range(K - 1) if k != 9]
    loops = [_pair(i, j, truth) for i, j in ((2, 12), (4, 15), (6, 17), (8, 19))]
    R0 = R_imu.copy()
    R0[10:] = _rz(jump - 3.0) @ R0[10:]
    scale = np.ones(K - 1)
    scale[9] = 1e-4
    p = FusionParams()
    fr = fuse_frame_rotations(R0, ts, R_imu, seq + loops, node_of, np.eye(3), p, scale)
    assert _heading_err_deg(fr.R, truth).max() < 0.1
    fr1 = fuse_frame_rotations(R0, ts, R_imu, seq + loops, node_of, np.eye(3), p)
    assert _heading_err_deg(fr1.R, truth)[10:].max() > 5.0
