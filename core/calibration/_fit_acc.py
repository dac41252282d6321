"""The accelerometer half of the VICON fit: channel order, bias and scales from gravity.

Low-motion samples (:func:`acc_samples`) give VICON's gravity direction in the body frame
against the raw counts; :func:`acc_lsq` fits every (axis, channel) pair and
:func:`fit_accelerometer` picks the signed permutation and refits without outliers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.errors import DataError
from core.hints import Idx3

from ._fit_data import UP, PreparedSet, best_signed_perm, perm_scales
from ._fit_gyro import GyroFit
from ._static import _moving_mean


@dataclass(frozen=True)
class AccFit:
    """The fitted accelerometer model.

    Attributes:
        perm: raw channel (0..2) of body ax, ay, az.
        bias: (3,) counts that read 0 g, body order.
        scales: (3,) signed g per count, body order.
        perm_cost: summed squared residual (g^2) of each signed permutation tried.
    """

    perm: Idx3
    bias: np.ndarray
    scales: np.ndarray
    perm_cost: dict[str, float]


def acc_samples(
    prep: Sequence[PreparedSet], gyro: GyroFit, acc_max_rate: float
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Low-motion samples of all sets: VICON gravity in the body frame vs raw acc counts.

    A sample is used when VICON covers it, it is not saturated and the 9-sample moving mean of
    the fitted gyro rate is below ``acc_max_rate`` rad/s. Returns ``(g (K, 3) unit body-frame
    gravity direction R^T e3, a (K, 3) raw counts of channels 0..2, per-set (N,) masks)``.
    """
    G, A, selections = [], [], []
    perm = list(gyro.perm)
    for p, off in zip(prep, gyro.offsets_s, strict=True):
        rates = (p.counts[:, 3:6][:, perm] - p.gyro_bias[perm]) * gyro.scales
        q = quat.slerp(p.vicon_ts, p.vicon_quat, p.ts + off)
        ok = np.isfinite(q).all(axis=1)
        rate = np.linalg.norm(_moving_mean(rates, 9), axis=1)
        sel = ok & (rate < acc_max_rate) & ~p.saturated.any(axis=1)
        gb = np.full((p.ts.shape[0], 3), np.nan)
        gb[ok] = quat.rotate(quat.conjugate(q[ok]), UP)
        G.append(gb[sel])
        A.append(p.counts[sel, :3])
        selections.append(sel)
    Gm, Am = np.vstack(G), np.vstack(A)
    if Gm.shape[0] < 20:
        raise DataError("fit_calibration", "too few low-motion samples to fit the accelerometer")
    return Gm, Am, tuple(selections)


def acc_lsq(g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``a_c = alpha[j, c] + beta[j, c] * g_j`` for every body axis j, channel c.

    ``g`` (K, 3) in g, ``a`` (K, 3) counts. Returns ``(alpha counts, beta counts per g,
    cost)``, each (3, 3); the cost is the summed squared residual in g (counts / beta), so
    channels with different slopes compare fairly.
    """
    alpha = np.zeros((3, 3))
    beta = np.zeros((3, 3))
    cost = np.zeros((3, 3))
    for j in range(3):
        M = np.column_stack([np.ones(g.shape[0]), g[:, j]])
        sol, *_ = np.linalg.lstsq(M, a, rcond=None)
        alpha[j], beta[j] = sol[0], sol[1]
        cost[j] = np.sum(((a - M @ sol) / np.where(sol[1] == 0, 1, sol[1])) ** 2, axis=0)
    return alpha, beta, cost


def fit_accelerometer(g: np.ndarray, a: np.ndarray, acc_max_dev_g: float) -> AccFit:
    """Accelerometer channel order, bias and scales from gravity ``g`` vs counts ``a``.

    The permutation is chosen on all samples; two passes then drop samples whose measured
    specific-force magnitude is more than ``acc_max_dev_g`` from 1 g (linear acceleration) or
    whose residual exceeds 4 x the median (at least 0.01 g), and refit.
    """
    alpha, beta, cost = acc_lsq(g, a)
    perm, _signs, table = best_signed_perm(cost, beta)
    for _ in range(2):
        bias = perm_scales(alpha, perm)
        scales = 1.0 / perm_scales(beta, perm)
        meas = (a[:, list(perm)] - bias) * scales
        dev = np.abs(np.linalg.norm(meas, axis=1) - 1.0)
        resid = np.linalg.norm(meas - g, axis=1)
        keep = (dev < acc_max_dev_g) & (resid < max(4 * np.median(resid), 0.01))
        alpha, beta, cost = acc_lsq(g[keep], a[keep])
    return AccFit(
        perm=perm,
        bias=perm_scales(alpha, perm),
        scales=1.0 / perm_scales(beta, perm),
        perm_cost=table,
    )
