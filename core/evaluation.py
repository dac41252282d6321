"""Accuracy metrics against a reference (VICON, BROAD) and ground-truth-free checks.

Conventions (see ``docs/evaluation.md``): quaternions ``(w, x, y, z)`` body -> world, ZYX Euler
angles ``(roll, pitch, yaw)``, angle differences wrapped to ``[-180, 180)`` degrees, times in
seconds on the estimate's own clock.

* :func:`evaluate_vicon` matches an estimate to VICON by timestamp (slerp of the estimate at the
  VICON times inside the overlap), removes one constant heading offset (a rotation about the
  world z axis fitted over the first ``align_seconds`` of the overlap) and reports roll / pitch /
  yaw MAE and RMSE and the mean geodesic error.
* :func:`estimate_clock_offset` (from :mod:`core.rates`, re-exported here) cross-correlates
  angular-rate magnitudes (reported, not applied).
* :func:`broad_errors` implements BROAD's official total / heading / inclination RMSE.
* :func:`gravity_consistency` and :func:`smoothness` need no ground truth.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core import quaternion as Q
from core.data import ImuSamples, Vicon
from core.errors import DataError
from core.rates import angular_rate_from_quat
from core.rates import estimate_clock_offset as estimate_clock_offset

AXES: tuple[str, ...] = ("roll", "pitch", "yaw")


def wrap_deg(a: np.ndarray) -> np.ndarray:
    """Wrap angles in degrees to ``[-180, 180)``."""
    return (np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------------------------
# VICON
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MatchedVicon:
    """An estimate sampled at the VICON frames inside the overlap.

    Attributes:
        ts: (K,) seconds, the VICON frame times mapped onto the estimate's clock
            (``t_vicon - clock_offset``).
        est: (K, 4) estimate slerped at ``ts`` (wxyz body -> world), *not* yaw-aligned.
        ref: (K, 4) VICON orientation at the same frames (wxyz body -> world, ``w >= 0``).
    """

    ts: np.ndarray
    est: np.ndarray
    ref: np.ndarray


@dataclass(frozen=True)
class VsViconMetrics:
    """Errors of an estimate against VICON (degrees).

    Attributes:
        mae_deg: mean absolute ZYX Euler error ``{"roll", "pitch", "yaw"}``, wrapped differences.
        rmse_deg: root-mean-square of the same differences.
        geodesic_mean_deg: mean rotation angle of ``q_ref^-1 o q_est`` (after yaw alignment).
        geodesic_rmse_deg: RMS of the same angle.
        n_matched: number of VICON frames scored (inside the overlap, finite).
        n_skipped: VICON frames outside the overlap or non-finite.
        yaw_offset_deg: heading rotation about world z applied to the estimate (0 if not aligned).
        clock_offset: seconds; VICON times were mapped as ``t_est = t_vicon - clock_offset``.
        t_start, t_end: first and last scored time, seconds on the estimate's clock.
        align_seconds: length of the window at the start of the overlap used for the alignment.
    """

    mae_deg: dict[str, float]
    rmse_deg: dict[str, float]
    geodesic_mean_deg: float
    geodesic_rmse_deg: float
    n_matched: int
    n_skipped: int
    yaw_offset_deg: float
    clock_offset: float
    t_start: float
    t_end: float
    align_seconds: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (floats and ints only)."""
        return asdict(self)


def match_vicon(
    ts: np.ndarray, quat: np.ndarray, vicon: Vicon, *, clock_offset: float = 0.0
) -> MatchedVicon:
    """Slerp the estimate ``(ts (N,), quat (N, 4))`` at the VICON frames inside the overlap.

    ``clock_offset`` (seconds) is the VICON clock minus the estimate clock: VICON frame ``k`` is
    compared with the estimate at ``vicon.ts[k] - clock_offset``. Non-finite VICON frames are
    skipped. Raises :class:`DataError` if no frame falls inside the estimate's time range.
    """
    ts = np.asarray(ts, dtype=np.float64)
    quat = np.asarray(quat, dtype=np.float64)
    if ts.ndim != 1 or quat.shape != (ts.shape[0], 4) or ts.shape[0] == 0:
        raise DataError("estimate", f"expected ts (N,) and quat (N, 4), got {ts.shape} and "
                        f"{quat.shape}")
    # unit quaternions without overflow (|q| ~ 1e300 squares to inf); zero, inf or NaN rows
    # become NaN and are skipped below like non-finite VICON frames
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        quat = quat / np.max(np.abs(quat), axis=1, keepdims=True)
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    rots = np.asarray(vicon.rots, dtype=np.float64)
    vts = np.asarray(vicon.ts, dtype=np.float64) - float(clock_offset)
    if rots.ndim != 3 or rots.shape[1:] != (3, 3) or vts.ndim != 1 \
            or rots.shape[0] != vts.shape[0]:
        raise DataError(vicon.source, f"expected rots (M, 3, 3) matching ts (M,), got "
                        f"{rots.shape} and {vts.shape}")
    finite = np.isfinite(vts) & np.isfinite(rots).all(axis=(1, 2))
    with np.errstate(all="ignore"):  # frames that are not rotations are skipped like NaN ones
        rr = np.where(finite[:, None, None], rots, np.eye(3))
        ortho = np.abs(np.einsum("mji,mjk->mik", rr, rr) - np.eye(3)).max(axis=(1, 2), initial=0)
        finite &= (ortho <= 1e-3) & (np.linalg.det(rr) > 0)
    inside = finite & (vts >= ts[0]) & (vts <= ts[-1])
    if not np.any(inside):
        fin = vts[np.isfinite(vts)]
        span = (f"[{fin.min():.3f}, {fin.max():.3f}] s after the clock offset" if fin.size
                else "no finite time")
        raise DataError(
            vicon.source,
            f"no valid VICON frame inside the estimate's time range "
            f"[{ts[0]:.3f}, {ts[-1]:.3f}] s (VICON covers {span})",
        )
    tq = vts[inside]
    est = Q.slerp(ts, quat, tq)
    ref = Q.from_matrix(rots[inside])
    ok = np.isfinite(est).all(axis=1) & np.isfinite(ref).all(axis=1)
    if not np.any(ok):
        raise DataError(vicon.source, "no finite estimate/VICON pair inside the overlap")
    return MatchedVicon(ts=tq[ok], est=est[ok], ref=ref[ok])


def yaw_alignment(est: np.ndarray, ref: np.ndarray) -> float:
    """Heading offset ``psi`` (radians) minimising ``sum_k ||Rz(psi) R_est,k - R_ref,k||_F^2``.

    Closed form: with ``M = sum_k R_est,k R_ref,k^T``, ``psi = atan2(M01 - M10, M00 + M11)``.
    The rotation is about the *world* z axis (left-multiplied), so it changes heading only and
    leaves the tilt of every sample untouched.
    """
    Re = Q.to_matrix(np.asarray(est, dtype=np.float64))
    Rr = Q.to_matrix(np.asarray(ref, dtype=np.float64))
    M = np.einsum("kij,klj->il", Re, Rr)
    return float(math.atan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1]))


def rotate_yaw(quat: np.ndarray, psi: float) -> np.ndarray:
    """Left-multiply ``quat (..., 4)`` by a rotation of ``psi`` radians about world z."""
    qz = np.array([math.cos(psi / 2.0), 0.0, 0.0, math.sin(psi / 2.0)])
    return Q.multiply(qz, np.asarray(quat, dtype=np.float64))


def evaluate_vicon(
    ts: np.ndarray,
    quat: np.ndarray,
    vicon: Vicon,
    *,
    align_yaw: bool = True,
    clock_offset: float = 0.0,
    align_seconds: float = 1.0,
) -> VsViconMetrics:
    """Roll / pitch / yaw errors of an estimate against VICON.

    Args:
        ts: (N,) estimate timestamps, seconds (increasing).
        quat: (N, 4) estimate, wxyz body -> world.
        vicon: reference; frames outside ``[ts[0], ts[-1]]`` (after the clock offset) and
            non-finite frames are skipped.
        align_yaw: remove one constant heading offset (rotation about world z) fitted over the
            first ``align_seconds`` of the overlap (the course rig rests there), see
            :func:`yaw_alignment`. This is the only alignment; tilt is never aligned.
        clock_offset: seconds, VICON clock minus estimate clock (0 = trust the timestamps).
        align_seconds: length of the alignment window, seconds (at least one frame is used).

    Returns:
        :class:`VsViconMetrics`; Euler differences are ZYX, wrapped to ``[-180, 180)`` degrees.
    """
    m = match_vicon(ts, quat, vicon, clock_offset=clock_offset)
    est = m.est
    psi = 0.0
    if align_yaw:
        window = m.ts <= m.ts[0] + float(align_seconds)
        window[0] = True
        psi = yaw_alignment(est[window], m.ref[window])
        est = rotate_yaw(est, psi)
    d = wrap_deg(np.degrees(Q.to_euler_zyx(est) - Q.to_euler_zyx(m.ref)))
    geo = np.degrees(Q.angle_between(est, m.ref))
    n_total = int(np.asarray(vicon.ts).shape[0])
    return VsViconMetrics(
        mae_deg={a: float(np.mean(np.abs(d[:, i]))) for i, a in enumerate(AXES)},
        rmse_deg={a: float(np.sqrt(np.mean(d[:, i] ** 2))) for i, a in enumerate(AXES)},
        geodesic_mean_deg=float(np.mean(geo)),
        geodesic_rmse_deg=float(np.sqrt(np.mean(geo**2))),
        n_matched=int(m.ts.shape[0]),
        n_skipped=n_total - int(m.ts.shape[0]),
        yaw_offset_deg=float(math.degrees(psi)),
        clock_offset=float(clock_offset),
        t_start=float(m.ts[0]),
        t_end=float(m.ts[-1]),
        align_seconds=float(align_seconds),
    )


def orientation_error_deg(ts: np.ndarray, quat: np.ndarray, vicon: Vicon, times: np.ndarray,
                          *, yaw_offset_deg: float = 0.0) -> np.ndarray:
    """Rotation angle between an estimate and VICON at ``times``, degrees.

    Args:
        ts, quat: the estimate, (N,) seconds and (N, 4) wxyz body -> world.
        vicon: the reference (its own clock = the estimate's).
        times: (K,) seconds on the estimate's clock (e.g. camera frames + time offset).
        yaw_offset_deg: heading rotation about world z applied to the estimate first (the
            ``yaw_offset_deg`` of its :func:`evaluate_vicon` result, so both agree).

    Returns:
        (K,) geodesic angle of ``q_ref^-1 o Rz(yaw) q_est``; NaN outside either time range.
    """
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    est = Q.slerp(np.asarray(ts, np.float64), np.asarray(quat, np.float64), times)
    est = rotate_yaw(est, math.radians(float(yaw_offset_deg)))
    vts = np.asarray(vicon.ts, dtype=np.float64)
    ref = Q.slerp(vts, Q.from_matrix(np.asarray(vicon.rots, np.float64)), times)
    out = np.degrees(Q.angle_between(est, ref))
    outside = (times < max(ts[0], vts[0])) | (times > min(ts[-1], vts[-1]))
    out[outside | ~np.isfinite(out)] = np.nan
    return out


def continuous_euler_deg(quat: np.ndarray) -> np.ndarray:
    """ZYX ``(roll, pitch, yaw)`` of ``quat (N, 4)`` (wxyz) in degrees, yaw unwrapped.

    Roll and pitch are as :func:`core.quaternion.to_euler_zyx`; yaw is continuous along the
    sequence (steps of more than 180 deg between neighbours are taken the short way), so a
    turn through +-180 deg plots as one curve. Non-finite rows stay NaN.
    """
    e = np.degrees(Q.to_euler_zyx(np.asarray(quat, dtype=np.float64)))
    yaw = e[:, 2]
    ok = np.isfinite(yaw)
    if ok.any():
        yaw[ok] = np.degrees(np.unwrap(np.radians(yaw[ok])))
    return e


# --------------------------------------------------------------------------------------------
# BROAD
# --------------------------------------------------------------------------------------------


def broad_error_angles(
    quat_est: np.ndarray, quat_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BROAD's per-sample error angles (radians) ``(total, heading, inclination)``.

    Error quaternion in the earth frame ``q_err = q_est o q_ref^-1`` (both sensor -> earth,
    wxyz); ``total = 2 acos|w|``, ``heading = 2 atan(|z| / |w|)``,
    ``inclination = 2 acos sqrt(w^2 + z^2)``. NaN references give NaN angles.
    """
    e = Q.multiply(np.asarray(quat_est, dtype=np.float64),
                   Q.inverse(np.asarray(quat_ref, dtype=np.float64)))
    e = e / np.linalg.norm(e, axis=-1, keepdims=True)
    w, z = np.abs(e[..., 0]), np.abs(e[..., 3])
    total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2.0 * np.arctan2(z, w)
    incl = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return total, heading, incl


def broad_errors(
    quat_est: np.ndarray, quat_ref: np.ndarray, movement: np.ndarray | None = None
) -> dict[str, float]:
    """BROAD's official metrics: RMSE (degrees) over the movement samples, NaN refs skipped.

    Args:
        quat_est: (N, 4) estimate sensor -> ENU, wxyz.
        quat_ref: (N, 4) reference (``opt_quat``); NaN rows are dropouts and are skipped.
        movement: (N,) bool mask of the scored samples (None = all).

    Returns:
        ``{"total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg", "n_scored"}``. No
        heading offset is removed, so for 6-D (magnetometer-free) estimators only
        ``inclination_rmse_deg`` is meaningful.
    """
    est = np.asarray(quat_est, dtype=np.float64)
    ref = np.asarray(quat_ref, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 4:
        raise DataError("estimate", f"estimate {est.shape} and reference {ref.shape} must both "
                        "be (N, 4)")
    mask = np.ones(est.shape[0], bool) if movement is None else np.asarray(movement, bool)
    if mask.shape != (est.shape[0],):
        raise DataError("movement", f"mask shape {mask.shape} != ({est.shape[0]},)")
    mask = mask & np.isfinite(ref).all(axis=1) & np.isfinite(est).all(axis=1)
    n = int(mask.sum())
    if n == 0:
        raise DataError("reference", "no finite reference sample inside the movement phases")
    total, heading, incl = broad_error_angles(est[mask], ref[mask])

    def rmse(a: np.ndarray) -> float:
        return float(np.degrees(np.sqrt(np.mean(a * a))))

    return {
        "total_rmse_deg": rmse(total),
        "heading_rmse_deg": rmse(heading),
        "inclination_rmse_deg": rmse(incl),
        "n_scored": n,
    }


def load_broad_groups(trials_json: str | Path | Mapping[str, Any]) -> dict[str, list[str]]:
    """Group name -> trial names from BROAD's ``trials.json`` (a path or the parsed dict)."""
    if isinstance(trials_json, Mapping):
        data = trials_json
    else:
        path = Path(trials_json)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise DataError(path, f"cannot read trials.json: {err}") from None
    try:
        groups: dict[str, list[str]] = {g["name"]: [] for g in data["groups"]}
        for trial, entry in data["trials"].items():
            for g in entry["groups"]:
                groups.setdefault(g, []).append(trial)
    except (KeyError, TypeError) as err:
        raise DataError("trials.json", f"unexpected layout ({err})") from None
    return groups


def broad_group_means(
    per_trial: Mapping[str, Mapping[str, float]], groups: Mapping[str, list[str]]
) -> dict[str, dict[str, float]]:
    """Mean of each metric over the trials of each group that are present in ``per_trial``.

    ``per_trial`` maps trial name (file stem) -> metrics dict (as from :func:`broad_errors`);
    groups with no present trial are left out. Each group's dict adds ``n_trials``.
    """
    out: dict[str, dict[str, float]] = {}
    for gname, members in groups.items():
        present = [per_trial[t] for t in members if t in per_trial]
        if not present:
            continue
        keys = [k for k in present[0] if k.endswith("_deg")]
        out[gname] = {k: float(np.mean([p[k] for p in present])) for k in keys}
        out[gname]["n_trials"] = len(present)
    return out


# --------------------------------------------------------------------------------------------
# Ground-truth-free checks
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GravityConsistency:
    """Angle (degrees) between measured acceleration and the predicted gravity direction.

    Attributes:
        mean_deg, median_deg, p95_deg: statistics over the low-motion samples used (NaN if none).
        n_used: number of samples used; fraction: ``n_used / N``.
        acc_tol_g, max_gyro: the thresholds that selected them.
    """

    mean_deg: float
    median_deg: float
    p95_deg: float
    n_used: int
    fraction: float
    acc_tol_g: float
    max_gyro: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def gravity_consistency(
    samples: ImuSamples,
    quat: np.ndarray,
    *,
    acc_tol_g: float = 0.05,
    max_gyro: float = 1.0,
) -> GravityConsistency:
    """Tilt consistency of an estimate with its own accelerometer, no ground truth needed.

    For each sample with ``| |a| - 1 g | <= acc_tol_g`` and ``|gyro| <= max_gyro`` (rad/s), the
    angle between ``a / |a|`` (body frame) and the predicted gravity direction ``R_t^T e3``
    (the up axis seen from the body; ``quat`` (N, 4) wxyz body -> world, one row per sample).
    """
    quat = np.asarray(quat, dtype=np.float64)
    n = len(samples)
    if quat.shape != (n, 4):
        raise DataError(samples.source, f"estimate has {quat.shape} rows, IMU has {n} samples")
    acc = np.asarray(samples.acc, dtype=np.float64)
    na = np.linalg.norm(acc, axis=1)
    wg = np.linalg.norm(np.asarray(samples.gyro, dtype=np.float64), axis=1)
    use = (np.abs(na - 1.0) <= acc_tol_g) & (wg <= max_gyro) & np.isfinite(quat).all(axis=1)
    k = int(use.sum())
    if k == 0:
        nan = float("nan")
        return GravityConsistency(nan, nan, nan, 0, 0.0, acc_tol_g, max_gyro)
    up_body = Q.rotate(Q.conjugate(quat[use]), np.array([0.0, 0.0, 1.0]))
    a = acc[use] / na[use, None]
    cosang = np.clip(np.sum(a * up_body, axis=1), -1.0, 1.0)
    ang = np.degrees(np.arccos(cosang))
    return GravityConsistency(
        mean_deg=float(np.mean(ang)),
        median_deg=float(np.median(ang)),
        p95_deg=float(np.percentile(ang, 95)),
        n_used=k,
        fraction=k / max(n, 1),
        acc_tol_g=float(acc_tol_g),
        max_gyro=float(max_gyro),
    )


@dataclass(frozen=True)
class Smoothness:
    """Smoothness of an orientation trajectory (no ground truth).

    Attributes:
        max_rate_dps: largest angular speed between consecutive samples, deg/s.
        rms_accel_dps2: RMS angular acceleration, deg/s^2.
        n_accel_outliers: samples whose angular acceleration exceeds ``accel_limit_dps2``.
        accel_limit_dps2: the outlier threshold used.
        max_jump_deg: largest rotation between two consecutive samples, degrees.
        gyro_residual_rms_dps: RMS of (estimate's angular velocity - gyro), deg/s, when the
            gyro was given (NaN otherwise).
    """

    max_rate_dps: float
    rms_accel_dps2: float
    n_accel_outliers: int
    accel_limit_dps2: float
    max_jump_deg: float
    gyro_residual_rms_dps: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def smoothness(
    ts: np.ndarray,
    quat: np.ndarray,
    *,
    gyro: np.ndarray | None = None,
    accel_limit_dps2: float = 20000.0,
) -> Smoothness:
    """Angular velocity / acceleration statistics of an estimate ``(ts (N,), quat (N, 4))``.

    Angular velocity (body frame) is ``rotvec(q_k^-1 o q_{k+1}) / dt_k``; angular acceleration
    its finite difference over the midpoint spacing. An outlier is a sample above
    ``accel_limit_dps2`` (default 20000 deg/s^2, beyond what a hand-rotated rig does). With
    ``gyro`` (N, 3) rad/s, the RMS residual between the estimate's rate and the gyro (at the
    left sample of each step) is reported too.
    """
    ts = np.asarray(ts, dtype=np.float64)
    quat = np.asarray(quat, dtype=np.float64)
    if ts.ndim != 1 or quat.shape != (ts.shape[0], 4) or ts.shape[0] < 3:
        raise DataError("estimate", f"need ts (N,) and quat (N, 4) with N >= 3, got "
                        f"{ts.shape} and {quat.shape}")
    t_mid, omega = angular_rate_from_quat(ts, quat)
    jumps = np.degrees(Q.angle_between(quat[:-1], quat[1:]))
    rate = np.degrees(np.linalg.norm(omega, axis=1))
    alpha = np.degrees(np.linalg.norm(np.diff(omega, axis=0), axis=1) / np.diff(t_mid))
    resid = float("nan")
    if gyro is not None:
        g = np.asarray(gyro, dtype=np.float64)
        if g.shape != (ts.shape[0], 3):
            raise DataError("gyro", f"expected ({ts.shape[0]}, 3), got {g.shape}")
        r = omega - g[:-1]
        resid = float(np.degrees(np.sqrt(np.nanmean(np.sum(r * r, axis=1)))))
    return Smoothness(
        max_rate_dps=float(np.nanmax(rate)),
        rms_accel_dps2=float(np.sqrt(np.nanmean(alpha**2))),
        n_accel_outliers=int(np.sum(alpha > accel_limit_dps2)),
        accel_limit_dps2=float(accel_limit_dps2),
        max_jump_deg=float(np.nanmax(jumps)),
        gyro_residual_rms_dps=resid,
    )
