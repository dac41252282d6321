"""core.vision.pairs: sequential pairs, loop closures on a revisiting sweep, bounded work."""

from __future__ import annotations

import numpy as np

from core import quaternion as quat
from core.panorama.camera import PinholeCamera
from core.vision.pairs import PairParams, select_pairs


def _sweep(K: int, total_deg: float, rate_hz: float = 17.0) -> tuple[np.ndarray, np.ndarray]:
    yaw = np.radians(np.linspace(0.0, total_deg, K))
    rpy = np.stack([np.zeros(K), 0.1 * np.sin(np.linspace(0, 6, K)), yaw], -1)
    return quat.to_matrix(quat.from_euler_zyx(rpy)), np.arange(K) / rate_hz


def test_loop_closures_are_found_where_the_sweep_revisits_a_view() -> None:
    R, ts = _sweep(300, 450.0)  # the last 90 deg look where the first 90 did
    ps = select_pairs(R, ts, np.ones(300, bool), PinholeCamera())
    loops = ps.ij[ps.loop]
    assert loops.shape[0] >= 20
    yaw = np.linspace(0.0, 450.0, 300)
    d = np.abs(((yaw[loops[:, 1]] - yaw[loops[:, 0]]) + 180) % 360 - 180)
    assert d.max() < 0.6 * 45 + 5  # the partners really look the same way
    assert np.all(ts[loops[:, 1]] - ts[loops[:, 0]] >= PairParams().min_loop_gap_s)
    assert np.all(loops[:, 0] < loops[:, 1])
    # sequential pairs are (k, k+s) among usable frames
    seq = ps.ij[~ps.loop]
    assert set(np.unique(seq[:, 1] - seq[:, 0]).tolist()) <= set(PairParams().steps)


def test_no_loop_closures_without_a_revisit_and_skipped_frames_are_left_out() -> None:
    R, ts = _sweep(200, 180.0)
    usable = np.ones(200, bool)
    usable[50:60] = False
    ps = select_pairs(R, ts, usable, PinholeCamera())
    assert not ps.loop.any()
    assert not np.isin(ps.ij, np.arange(50, 60)).any()
    # a skipped frame is bridged by the longer steps
    assert ((ps.ij[:, 0] == 49) & (ps.ij[:, 1] == 61)).any() or \
        ((ps.ij[:, 0] < 50) & (ps.ij[:, 1] > 59)).any()


def test_pairs_stay_bounded_per_frame_for_thousands_of_frames() -> None:
    K = 4000
    R, ts = _sweep(K, 360.0 * 6)  # six turns: every view is revisited many times
    p = PairParams()
    ps = select_pairs(R, ts, np.ones(K, bool), PinholeCamera(), p)
    n_queries = (K + p.loop_stride - 1) // p.loop_stride
    assert ps.loop.sum() <= n_queries * p.max_loops_per_frame
    assert len(ps) <= K * len(p.steps) + n_queries * p.max_loops_per_frame
    assert ps.loop.sum() > K // 4  # and the revisits are found
