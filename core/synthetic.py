"""The synthetic rig: a known, smooth hand-rotated trajectory and what the course's sensors see.

:func:`make_rig` builds, deterministically per seed and with no download:

* a ground-truth orientation (body -> world, wxyz): level and at rest for ``static_s``
  seconds, then a yaw sweep of ``yaw_sweep_deg`` (default 400 deg, so a camera on body +x
  paints a full panorama) with roll / pitch excursions of about +-30 deg (sums of sinusoids
  under smooth envelopes, so the angular velocity is smooth);
* raw IMU counts in the course's (7, N) layout through the *inverse* of a calibration (channel
  order, signs, scales, accelerometer bias; a constant gyro bias near the calibration's), with
  white noise like the real sets' static noise, 10-bit quantisation and clipping (channels with
  a negative bias live in the sign-flipped range -1023..0, like the shared copies' ax, ay),
  jittering 6-14 ms time steps, a unix-like start time, optional gyro saturation;
* VICON at 100 Hz (rotations body -> world, small noise, a few short NaN dropout runs,
  starting slightly before / after the IMU);
* camera frames at ``camera_rate_hz`` rendered from an equirectangular world image (one of the
  CC0 Poly Haven panoramas shipped inside the viser wheel) with
  :func:`core.panorama.render.render_camera_frames`, with what a hand-held webcam adds (see
  :class:`CameraEffects`; ``camera_preset="webcam"`` draws them per seed, ``"ideal"`` has
  none): a camera-IMU delay (frames stamped late), a small fixed camera-body misalignment
  ``R_body_cam``, motion blur over the exposure time and stretches of low texture (defocused /
  dark views).

:func:`write_rig` writes the course layout (``imu/imuRawN.p``, ``vicon/viconRotN.p``,
``cam/camN.p``) with plain pickles the project's safe loader reads back.

Conventions: quaternions wxyz body -> world; body x forward (camera axis), y left, z up; world
z up; the accelerometer reads ``R^T (e3 + a_lin)`` in g (+1 g on the up axis at rest).
"""

from __future__ import annotations

import json
import math
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core import quaternion as quat
from core.calibration import Calibration, default_calibration
from core.data import Camera, RawImu, Trajectory, Vicon
from core.errors import DataError, OutputExistsError

#: World images that ship in the viser wheel (``viser/_assets/hdri``) that the rig cycles
#: through per seed (``world_image=None``: seed k uses ``WORLD_IMAGES[k % len]``, skipping
#: names missing from the installed wheel). Seed 0 keeps the historical default. The mostly
#: sky ``lebombo_1k.jpg`` (a tenth of the others' corners) is left out of the cycle but can be
#: chosen explicitly.
WORLD_IMAGES = (
    "st_fagans_interior_1k.jpg",
    "empty_warehouse_01_1k.jpg",
    "studio_small_03_1k.jpg",
    "potsdamer_platz_1k.jpg",
    "forest_slope_1k.jpg",
    "venice_sunset_1k.jpg",
    "rooitou_park_1k.jpg",
    "kiara_1_dawn_1k.jpg",
    "dikhololo_night_1k.jpg",
)
DEFAULT_WORLD = "st_fagans_interior_1k.jpg"

#: ``camera_preset`` values of :func:`make_rig`.
CAMERA_PRESETS = ("webcam", "ideal")

#: Held gyro output while over range, counts above zero-rate (wx, wy, wz), as in the shared
#: sets (about 382.5, 383.5, 382 counts vs zero-rate 373.6, 375.4, 369.6).
HOLD_OFFSET_COUNTS = (8.9, 8.1, 12.4)

#: Unix time of the first IMU sample is ``START_UNIX + U(0, 1e6)`` s.
START_UNIX = 1.3e9


def _hdri_dir() -> Path:
    # located without importing viser (its import costs ~0.4 s; make_rig(with_camera=False)
    # only needs the file names)
    import importlib.util

    spec = importlib.util.find_spec("viser")
    if spec is None or not spec.submodule_search_locations:  # pragma: no cover - a dependency
        raise DataError("viser", "viser is not installed; it ships the world images")
    return Path(next(iter(spec.submodule_search_locations))).resolve() / "_assets" / "hdri"


def list_world_images() -> list[str]:
    """Names of the equirectangular images available in the installed viser wheel."""
    d = _hdri_dir()
    return sorted(p.name for p in d.glob("*.jpg")) if d.is_dir() else []


def world_for_seed(seed: int) -> str:
    """The world image a rig of ``seed`` uses by default: ``WORLD_IMAGES[seed % n]`` among the
    names present in the installed viser wheel (seed 0: :data:`DEFAULT_WORLD`)."""
    have = set(list_world_images())
    names = [n for n in WORLD_IMAGES if n in have] or [DEFAULT_WORLD]
    return names[int(seed) % len(names)]


def load_world_image(name: str = DEFAULT_WORLD) -> np.ndarray:
    """An equirectangular world image ``(H, W, 3)`` uint8 RGB (2:1, row 0 = straight up).

    ``name`` is a file name in viser's ``_assets/hdri`` folder (see :func:`list_world_images`)
    or a path to any image file.
    """
    import cv2

    p = Path(name)
    if not p.is_file():
        p = _hdri_dir() / name
    if not p.is_file():
        raise DataError(
            name, f"world image not found (available: {', '.join(list_world_images()) or 'none'})"
        )
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(p, "cannot decode the world image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


# --------------------------------------------------------------------------------------------
# Motion


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


@dataclass(frozen=True)
class Motion:
    """The analytic ground-truth motion (times in seconds relative to the first IMU sample).

    Roll and pitch are sums of sinusoids under a smooth envelope; yaw is the integral of a
    positive, smoothly ramped rate (plus an optional fast spin burst that saturates the gyro).
    """

    static_s: float
    yaw_base: float  # rad/s
    yaw_terms: tuple[tuple[float, float, float], ...]  # (amp rad/s, freq Hz, phase)
    roll_terms: tuple[tuple[float, float, float], ...]  # (amp rad, freq Hz, phase)
    pitch_terms: tuple[tuple[float, float, float], ...]
    acc_terms: tuple[tuple[float, float, float, int], ...]  # (amp g, freq, phase, world axis)
    spin: tuple[float, float, float] | None  # (centre s, width s, peak rad/s) yaw burst
    ramp_s: float = 0.25
    envelope_s: float = 2.0
    grid_dt: float = 1e-3
    t_end: float = 0.0
    _yaw_grid: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        """d yaw / dt in rad/s."""
        t = np.asarray(t, dtype=np.float64)
        u = t - self.static_s
        r = np.full_like(t, self.yaw_base)
        for a, f, ph in self.yaw_terms:
            r = r + a * np.sin(2 * math.pi * f * u + ph)
        r = r * _smoothstep(u / self.ramp_s)
        if self.spin is not None:
            c, w, peak = self.spin
            r = r + peak * np.exp(-0.5 * ((t - c) / w) ** 2)
        return r

    def _sines(self, t: np.ndarray, terms: tuple[tuple[float, float, float], ...]) -> np.ndarray:
        u = np.asarray(t, dtype=np.float64) - self.static_s
        s = np.zeros_like(u)
        for a, f, ph in terms:
            s = s + a * (np.sin(2 * math.pi * f * u + ph) - math.sin(ph))
        return s * _smootherstep(u / self.envelope_s)

    def yaw(self, t: np.ndarray) -> np.ndarray:
        """Yaw (rad), the integral of :meth:`yaw_rate` from 0 (a fine-grid integral)."""
        t = np.asarray(t, dtype=np.float64)
        g = self._yaw_grid
        i = np.clip(np.floor(t / self.grid_dt).astype(np.int64), 0, g.shape[0] - 1)
        t0 = i * self.grid_dt
        tt = np.maximum(t, 0.0)
        # midpoint rule on the partial step (error ~ dt^3 * yaw''' / 24 per step)
        return g[i] + (tt - t0) * self.yaw_rate(0.5 * (t0 + tt))

    def rpy(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) ZYX Euler angles (roll, pitch, yaw) in radians."""
        t = np.asarray(t, dtype=np.float64)
        return np.stack(
            [self._sines(t, self.roll_terms), self._sines(t, self.pitch_terms), self.yaw(t)], -1
        )

    def quat(self, t: np.ndarray) -> np.ndarray:
        """(N, 4) orientation wxyz body -> world."""
        return quat.from_euler_zyx(self.rpy(t))

    def omega_body(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) body-frame angular velocity in rad/s (exact ZYX kinematics)."""
        t = np.asarray(t, dtype=np.float64)
        h = 1e-5
        rp = (self.rpy(t + h)[:, :2] - self.rpy(t - h)[:, :2]) / (2 * h)
        roll, pitch = self._sines(t, self.roll_terms), self._sines(t, self.pitch_terms)
        droll, dpitch, dyaw = rp[:, 0], rp[:, 1], self.yaw_rate(t)
        sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
        return np.stack(
            [droll - dyaw * sp, dpitch * cr + dyaw * sr * cp, -dpitch * sr + dyaw * cr * cp], -1
        )

    def lin_acc_world(self, t: np.ndarray) -> np.ndarray:
        """(N, 3) linear acceleration of the IMU in the world frame, g."""
        t = np.asarray(t, dtype=np.float64)
        u = t - self.static_s
        a = np.zeros((t.shape[0], 3))
        env = _smootherstep(u / self.envelope_s)
        for amp, f, ph, ax in self.acc_terms:
            a[:, ax] += amp * np.sin(2 * math.pi * f * u + ph) * env
        return a


def _make_motion(
    rng: np.random.Generator,
    duration_s: float,
    static_s: float,
    yaw_sweep_deg: float,
    tilt_deg: float,
    saturation: bool,
    spin_peak_rad_s: float,
) -> Motion:
    t_motion = max(duration_s - static_s, 1.0)

    def terms(amps_deg: list[float], freqs: list[float]) -> tuple[tuple[float, float, float], ...]:
        return tuple(
            (
                math.radians(a) * rng.uniform(0.8, 1.2),
                f * rng.uniform(0.8, 1.25),
                rng.uniform(0, 2 * math.pi),
            )
            for a, f in zip(amps_deg, freqs, strict=True)
        )

    k = tilt_deg / 30.0
    roll = terms([18 * k, 8 * k, 3 * k], [0.09, 0.27, 0.6])
    pitch = terms([20 * k, 9 * k, 3 * k], [0.07, 0.21, 0.5])
    base = math.radians(yaw_sweep_deg) / t_motion
    yaw_terms = (
        (0.5 * base, rng.uniform(0.05, 0.09), rng.uniform(0, 2 * math.pi)),
        (0.3 * base, rng.uniform(0.2, 0.35), rng.uniform(0, 2 * math.pi)),
    )
    acc_terms = tuple(
        (rng.uniform(0.01, 0.03), rng.uniform(0.4, 1.5), rng.uniform(0, 2 * math.pi), ax)
        for ax in (0, 1, 2)
    )
    spin = None
    if saturation:
        spin = (static_s + 0.55 * t_motion, 0.12, spin_peak_rad_s)
    m = Motion(
        static_s=static_s,
        yaw_base=base,
        yaw_terms=yaw_terms,
        roll_terms=roll,
        pitch_terms=pitch,
        acc_terms=acc_terms,
        spin=spin,
    )
    # yaw on a fine grid from t = 0 by the midpoint rule, the same rule Motion.yaw uses on the
    # partial step, so yaw(t) is continuous at the grid nodes
    n = int(math.ceil((duration_s + 2.0) / m.grid_dt)) + 2
    r = m.yaw_rate((np.arange(n - 1) + 0.5) * m.grid_dt)
    yaw = np.concatenate([[0.0], np.cumsum(r * m.grid_dt)])
    object.__setattr__(m, "_yaw_grid", yaw)
    object.__setattr__(m, "t_end", float(duration_s))
    return m


# --------------------------------------------------------------------------------------------
# Camera effects (what a hand-held webcam does to the frames)

#: Ramp time (s) at each end of a low-texture window (raised cosine in and out).
LOW_TEXTURE_RAMP_S = 0.25
#: A dark stretch also smears detail by this much (Gaussian std, px, at the peak), as a
#: webcam's longer exposure and noise reduction do in low light.
DARK_SMEAR_PX = 2.5
#: ... and multiplies the pixel noise by this (the sensor gain goes up in low light).
DARK_NOISE = 2.0


@dataclass(frozen=True)
class CameraEffects:
    """What the synthetic webcam does to its frames (seconds, degrees).

    Attributes:
        preset: ``"webcam"`` or ``"ideal"`` (the values below were drawn from it per seed,
            then explicit :func:`make_rig` arguments override them).
        delay_s: the camera stamps its frames late by this: a frame stamped ``t`` (camera
            clock) was exposed around IMU time ``t - delay_s`` (the middle of its exposure),
            so the true ``time_offset`` (IMU clock minus camera clock) is ``-delay_s``.
        misalignment_deg: rotation angle of the fixed camera-body rotation ``R_body_cam``.
        misalignment_axis: (3,) unit axis of that rotation in the body frame (random per seed).
        exposure_s: exposure time; a frame is the mean of the views over
            ``[t_mid - exposure_s / 2, t_mid + exposure_s / 2]`` (0 = no motion blur).
        low_texture: windows ``(start_s, end_s, kind, strength)`` in camera-stamp seconds
            relative to the first IMU sample; ``kind`` ``"defocus"`` (Gaussian blur of
            ``strength`` px std at the peak: the camera too close to a surface to focus) or
            ``"dark"`` (exposure gain ``strength`` at the peak, detail smeared by
            :data:`DARK_SMEAR_PX`, noise times :data:`DARK_NOISE`). Each ramps in and out over
            :data:`LOW_TEXTURE_RAMP_S`.
    """

    preset: str = "ideal"
    delay_s: float = 0.0
    misalignment_deg: float = 0.0
    misalignment_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    exposure_s: float = 0.0
    low_texture: tuple[tuple[float, float, str, float], ...] = ()

    @property
    def time_offset_s(self) -> float:
        """True ``time_offset`` = IMU clock minus camera clock = ``-delay_s``."""
        return -float(self.delay_s)

    @property
    def R_body_cam(self) -> np.ndarray:
        """(3, 3) rotation mapping camera-frame rays into the body frame."""
        rv = math.radians(self.misalignment_deg) * np.asarray(self.misalignment_axis, float)
        return quat.to_matrix(quat.from_rotvec(rv[None]))[0]

    def levels(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """Per-frame low-texture effects at camera-stamp times ``t`` (s, relative to the first
        IMU sample): ``defocus_px`` (Gaussian std, px), ``gain`` (exposure factor) and
        ``noise_scale`` (factor on the pixel noise), each ``(K,)``."""
        t = np.asarray(t, dtype=np.float64)
        out = {"defocus_px": np.zeros(t.shape), "gain": np.ones(t.shape),
               "noise_scale": np.ones(t.shape)}
        for a, b, kind, strength in self.low_texture:
            ramp = max(min(LOW_TEXTURE_RAMP_S, 0.5 * (b - a)), 1e-6)
            x = np.clip(np.minimum(t - a, b - t) / ramp, 0.0, 1.0)
            lvl = 0.5 - 0.5 * np.cos(math.pi * x)
            if kind == "defocus":
                out["defocus_px"] = np.maximum(out["defocus_px"], strength * lvl)
            elif kind == "dark":
                out["gain"] = np.minimum(out["gain"], 1.0 - (1.0 - strength) * lvl)
                out["defocus_px"] = np.maximum(out["defocus_px"], DARK_SMEAR_PX * lvl)
                out["noise_scale"] = np.maximum(out["noise_scale"], 1.0 + (DARK_NOISE - 1) * lvl)
            else:
                raise DataError("synthetic", f"unknown low-texture kind {kind!r}")
        return out

    def to_json(self) -> dict:
        """A JSON-ready dict (with the derived ``time_offset_s`` and ``R_body_cam``)."""
        return {
            "preset": self.preset,
            "delay_s": float(self.delay_s),
            "time_offset_s": self.time_offset_s,
            "misalignment_deg": float(self.misalignment_deg),
            "misalignment_axis": [float(v) for v in self.misalignment_axis],
            "R_body_cam": self.R_body_cam.tolist(),
            "exposure_s": float(self.exposure_s),
            "low_texture": [[float(a), float(b), k, float(s)] for a, b, k, s in self.low_texture],
        }

    @classmethod
    def from_json(cls, d: dict) -> CameraEffects:
        """Inverse of :meth:`to_json`."""
        try:
            return cls(
                preset=str(d["preset"]),
                delay_s=float(d["delay_s"]),
                misalignment_deg=float(d["misalignment_deg"]),
                misalignment_axis=tuple(float(v) for v in d["misalignment_axis"]),  # type: ignore[arg-type]
                exposure_s=float(d["exposure_s"]),
                low_texture=tuple((float(a), float(b), str(k), float(s))
                                  for a, b, k, s in d["low_texture"]),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise DataError("camera truth", f"malformed camera effects: {err}") from err


def camera_effects(
    seed: int,
    preset: str = "webcam",
    *,
    delay_s: float | None = None,
    misalignment_deg: float | None = None,
    exposure_s: float | None = None,
    low_texture: bool | None = None,
    span_s: tuple[float, float] = (3.0, 39.8),
) -> CameraEffects:
    """The camera effects of a rig: drawn per ``seed`` from ``preset``, then overridden.

    ``"webcam"``: delay U(20, 60) ms, misalignment U(1, 2) deg about a uniformly random axis,
    exposure U(20, 40) ms, two low-texture windows of 1.2-2 s inside ``span_s`` (s, camera
    stamps relative to the first IMU sample): one defocused (blur 6-9 px) in one half of the
    span, one dark (gain 0.5-0.6, noise x2, 2.5 px smear) in
    the other (a window that does not fit in its half, on spans shorter than ~4.5 s, is left
    out). ``"ideal"``: none of these. The draws use a
    stream of their own, so the IMU, VICON and the frame times do not depend on them, and
    every draw is made whatever is overridden (overriding one effect keeps the others).
    """
    if preset not in CAMERA_PRESETS:
        raise DataError("synthetic", f"camera_preset must be one of {CAMERA_PRESETS}: {preset!r}")
    g = np.random.default_rng([int(seed), 0xCA3E7A])
    d_delay = float(g.uniform(0.020, 0.060))
    d_angle = float(g.uniform(1.0, 2.0))
    axis = g.normal(size=3)
    axis = axis / np.linalg.norm(axis)
    d_exposure = float(g.uniform(0.020, 0.040))
    a0, a1 = span_s
    half = 0.5 * (a1 - a0)
    windows = []
    order = ("defocus", "dark") if g.random() < 0.5 else ("dark", "defocus")
    for i, kind in enumerate(order):
        length = float(g.uniform(1.2, 2.0))
        lo = a0 + i * half + 0.25
        hi = max(lo, a0 + (i + 1) * half - 0.25 - length)
        start = float(g.uniform(lo, hi))
        strength = float(g.uniform(6.0, 9.0)) if kind == "defocus" else float(g.uniform(0.5, 0.6))
        if half > length + 0.5:
            windows.append((start, start + length, kind, strength))
    windows.sort()
    webcam = preset == "webcam"
    eff = CameraEffects(
        preset=preset,
        delay_s=(d_delay if webcam else 0.0) if delay_s is None else float(delay_s),
        misalignment_deg=(d_angle if webcam else 0.0)
        if misalignment_deg is None else float(misalignment_deg),
        misalignment_axis=tuple(float(v) for v in axis),  # type: ignore[arg-type]
        exposure_s=(d_exposure if webcam else 0.0) if exposure_s is None else float(exposure_s),
        low_texture=tuple(windows) if (webcam if low_texture is None else low_texture) else (),
    )
    if not (math.isfinite(eff.delay_s) and abs(eff.delay_s) <= 0.5):
        raise DataError("synthetic", f"camera_delay_s must be within +-0.5 s: {eff.delay_s}")
    if not (math.isfinite(eff.misalignment_deg) and 0.0 <= eff.misalignment_deg <= 45.0):
        raise DataError("synthetic",
                        f"camera_misalignment_deg must be in [0, 45]: {eff.misalignment_deg}")
    if not (math.isfinite(eff.exposure_s) and 0.0 <= eff.exposure_s <= 0.2):
        raise DataError("synthetic", f"camera_exposure_s must be in [0, 0.2] s: {eff.exposure_s}")
    return eff


# --------------------------------------------------------------------------------------------
# Rig


@dataclass(frozen=True)
class SyntheticRig:
    """A synthetic recording with its ground truth.

    Attributes:
        raw_imu: the IMU in course form (unix seconds, (N, 6) float counts, file order).
        vicon: VICON (M valid frames, NaN dropouts already removed; ``n_dropped`` of them).
        camera: camera frames (K, 240, 320, 3) uint8 at ``camera.ts``, or None.
        truth: true orientation at the IMU timestamps (wxyz body -> world).
        calibration: the calibration whose inverse produced the counts.
        gyro_bias_counts: (3,) true gyro zero-rate counts, body axis order.
        gyro_bias_rad_s: (3,) the same expressed in rad/s (0 if the bias equals the
            calibration's default).
        truth_gyro: (N, 3) true body angular velocity at the IMU times, rad/s.
        truth_acc: (N, 3) true specific force at the IMU times, g.
        gyro_saturated: (N, 3) bool, True where a gyro count was clipped.
        static_samples: IMU samples before the motion starts.
        static_s: seconds of the static start.
        vicon_raw_ts: (M0,) VICON timestamps as written (including the NaN frames).
        vicon_raw_rots: (M0, 3, 3) VICON rotations as written (NaN in dropouts).
        vicon_clock_offset_s: t_vicon = t_imu + offset (0 by default).
        world_image: name of the world image of the camera.
        seed: the seed.
        motion: the analytic motion (``motion.quat(t - t0)`` evaluates the truth anywhere).
        gyro_bias_drift: (N, 3) rad/s, the random-walk part of the gyro bias (body axes) on
            top of ``gyro_bias_rad_s``; zeros when ``gyro_bias_walk=0``.
        camera_time_offset_s: true ``time_offset`` of the camera, IMU clock minus camera clock
            (``-camera_delay_s``): a frame stamped ``t`` was taken at IMU time
            ``t + camera_time_offset_s`` (the middle of its exposure).
        R_body_cam: (3, 3) true camera -> body rotation the frames were rendered with.
        camera_effects: every camera effect (delay, misalignment, exposure, low-texture
            windows); set with or without camera frames.
    """

    raw_imu: RawImu
    vicon: Vicon
    camera: Camera | None
    truth: Trajectory
    calibration: Calibration
    gyro_bias_counts: np.ndarray
    gyro_bias_rad_s: np.ndarray
    truth_gyro: np.ndarray
    truth_acc: np.ndarray
    gyro_saturated: np.ndarray
    static_samples: int
    static_s: float
    vicon_raw_ts: np.ndarray
    vicon_raw_rots: np.ndarray
    vicon_clock_offset_s: float
    world_image: str
    seed: int
    motion: Motion = field(repr=False)
    gyro_bias_drift: np.ndarray | None = field(default=None, repr=False)
    camera_time_offset_s: float = 0.0
    R_body_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    camera_effects: CameraEffects = field(default_factory=CameraEffects)

    def orientation_at(self, ts: np.ndarray) -> np.ndarray:
        """True orientation (N, 4) wxyz at IMU-clock unix times ``ts``."""
        return self.motion.quat(np.asarray(ts, dtype=np.float64) - self.raw_imu.ts[0])

    def camera_rotations_at(self, cam_ts: np.ndarray) -> np.ndarray:
        """(K, 3, 3) true camera -> world rotations of frames stamped ``cam_ts`` (camera clock,
        unix s): ``R_world_body(cam_ts + camera_time_offset_s) @ R_body_cam`` (the middle of
        each exposure)."""
        q = self.orientation_at(np.asarray(cam_ts, dtype=np.float64) + self.camera_time_offset_s)
        return quat.to_matrix(q) @ self.R_body_cam

    def camera_trajectory(self) -> Trajectory:
        """The true camera orientation as a trajectory on the camera clock: at
        ``truth.ts - camera_time_offset_s``, quaternions (wxyz camera -> world)
        ``truth.quat * q(R_body_cam)``. Stitching the frames with it (time offset 0, identity
        camera rotation) places each frame at its true orientation (middle of the exposure)."""
        q_bc = quat.from_matrix(self.R_body_cam[None])
        q = quat.multiply(self.truth.quat, np.broadcast_to(q_bc, self.truth.quat.shape))
        return Trajectory(ts=self.truth.ts - self.camera_time_offset_s, quat=q)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], np.asarray(mask, bool), [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _quantise(x: np.ndarray, negative: np.ndarray) -> np.ndarray:
    """Round to counts and clip to the 10-bit range (-1023..0 for sign-flipped channels)."""
    q = np.round(x)
    lo = np.where(negative, -1023.0, 0.0)
    hi = np.where(negative, 0.0, 1023.0)
    return np.clip(q, lo, hi)


#: Motion blur: sub-renders are spaced at most this far apart (px, at the image centre) over
#: the exposure; at most :data:`BLUR_MAX_SAMPLES` per frame.
BLUR_SPACING_PX = 1.5
BLUR_MAX_SAMPLES = 12


def _exposure_rotations(
    motion: Motion, t_mid: np.ndarray, exposure_s: float, R_body_cam: np.ndarray,
    focal_px: float | None = None,
) -> list[np.ndarray]:
    """Per frame, the (S_k, 3, 3) camera -> world rotations at S_k evenly spread times over the
    exposure ``[t - e/2, t + e/2]`` (midpoints of S_k equal parts; a box shutter). S_k is the
    angular sweep over the exposure in pixels at the image centre over
    :data:`BLUR_SPACING_PX`, at least 1, at most :data:`BLUR_MAX_SAMPLES`."""
    from core.panorama.camera import PinholeCamera

    if focal_px is None:
        cam = PinholeCamera()
        focal_px = max(cam.fx, cam.fy)
    half = 0.5 * exposure_s
    qa, qb = motion.quat(t_mid - half), motion.quat(t_mid + half)
    sweep_px = quat.angle_between(qa, qb) * focal_px
    n = np.clip(np.ceil(sweep_px / BLUR_SPACING_PX), 1, BLUR_MAX_SAMPLES).astype(int)
    out = []
    for t, k in zip(t_mid, n, strict=True):
        ts = t - half + exposure_s * (np.arange(k) + 0.5) / k
        out.append(quat.to_matrix(motion.quat(ts)) @ R_body_cam)
    return out


def make_rig(
    seed: int = 0,
    *,
    duration_s: float = 40.0,
    rate_hz: float = 100.0,
    static_s: float = 3.0,
    yaw_sweep_deg: float = 400.0,
    tilt_deg: float = 30.0,
    saturation: bool = False,
    gyro_range_dps: float = 400.0,
    spin_peak_dps: float = 600.0,
    saturation_mode: str = "hold",
    hold_s: float = 0.3,
    with_camera: bool = True,
    camera_rate_hz: float = 17.0,
    camera_start_s: float = 3.0,
    world_image: str | None = None,
    camera_preset: str = "webcam",
    camera_delay_s: float | None = None,
    camera_misalignment_deg: float | None = None,
    camera_exposure_s: float | None = None,
    low_texture: bool | None = None,
    calibration: Calibration | None = None,
    gyro_noise_counts: float = 0.55,
    acc_noise_counts: float = 0.3,
    gyro_bias_offset_counts: float = 1.5,
    gyro_bias_walk: float = 1.5e-3,
    lin_acc: bool = True,
    vicon_rate_hz: float = 100.0,
    vicon_noise_deg: float = 0.05,
    vicon_dropouts: int = 3,
    vicon_clock_offset_s: float = 0.0,
    vicon_ts_jitter_s: float = 0.0,
    progress: bool = False,
) -> SyntheticRig:
    """Build a synthetic recording (deterministic per ``seed``; < 1 s without camera).

    Args:
        seed: random seed (trajectory shape, noise, biases, dropouts, time steps).
        duration_s: IMU recording length, seconds.
        rate_hz: mean IMU rate; time steps are uniform in [0.6, 1.4] / rate_hz (6-14 ms).
        static_s: seconds at rest (level, yaw 0) at the start.
        yaw_sweep_deg: total yaw turned after the static start (>= 360 for a full panorama).
        tilt_deg: scale of the roll / pitch excursions (about +-tilt_deg).
        saturation: add a fast yaw spin burst (``spin_peak_dps``) beyond the gyro range.
        gyro_range_dps: gyro amplifier range; counts beyond zero-rate +- this are clipped.
        saturation_mode: what the gyro outputs while over range: ``"hold"`` (default, as in
            the shared sets 1, 2, 4, 5: all three channels freeze near zero-rate +
            ``HOLD_OFFSET_COUNTS`` for the over-range time plus ``hold_s``) or ``"clip"``
            (each channel clipped at its range, a plateau at the rail).
        with_camera: render camera frames (needs :mod:`core.panorama.render`).
        camera_rate_hz: camera frame rate; frames start ``camera_start_s`` after the IMU.
        world_image: world panorama (see :func:`load_world_image`); None = per seed
            (:func:`world_for_seed`; seed 0: :data:`DEFAULT_WORLD`).
        camera_preset: ``"webcam"`` (default: realistic effects drawn per seed, see
            :func:`camera_effects`) or ``"ideal"`` (none: frames at the stamps' true
            orientation, identity ``R_body_cam``, no blur). The four arguments below override
            single effects (None = the preset's). The preset never changes the IMU, VICON or
            the frame stamps.
        camera_delay_s: the camera stamps frames late by this (s); true time offset = -delay.
        camera_misalignment_deg: angle of the fixed ``R_body_cam`` (random axis per seed).
        camera_exposure_s: exposure time (s) for the motion blur (0 = none).
        low_texture: add the defocused / dark low-texture windows.
        calibration: calibration whose inverse makes the counts (default: the shipped one).
        gyro_noise_counts, acc_noise_counts: white noise std in counts (before rounding).
        gyro_bias_offset_counts: the true gyro bias differs from the calibration's default
            by U(-x, x) counts per axis.
        gyro_bias_walk: gyro bias instability, rad/s/sqrt(s): on top of the constant bias the
            zero-rate output wanders as a random walk starting at 0 at the first sample (so
            the static-start bias estimate is right at first and slowly goes stale, as on a
            real MEMS gyro; ~0.3 deg/s after 40 s at the default, enough to make plain
            integration drift by a few degrees). 0 = constant bias.
        lin_acc: add small linear accelerations (+-0.01-0.03 g) while moving.
        vicon_rate_hz, vicon_noise_deg: VICON rate and rotation noise (deg, per axis std).
        vicon_dropouts: number of short NaN runs (2-12 frames) in VICON.
        vicon_clock_offset_s: t_vicon = t_imu + offset in the written VICON timestamps.
        vicon_ts_jitter_s: uniform +- jitter of the VICON timestamps (the real files show
            several ms); frames themselves stay regular.
        progress: show a progress bar while rendering the camera frames.
    """
    if duration_s <= static_s + 1.0:
        raise DataError("synthetic", "duration_s must exceed static_s by at least 1 s")
    if rate_hz <= 0 or camera_rate_hz <= 0 or vicon_rate_hz <= 0:
        raise DataError("synthetic", "rates must be positive")
    cam_end_s = duration_s - 0.2
    effects = camera_effects(
        seed, camera_preset, delay_s=camera_delay_s, misalignment_deg=camera_misalignment_deg,
        exposure_s=camera_exposure_s, low_texture=low_texture,
        span_s=(max(camera_start_s, static_s + 1.0), cam_end_s),
    )
    world_name = world_for_seed(seed) if world_image is None else world_image
    calib = default_calibration() if calibration is None else calibration
    rng = np.random.default_rng(seed)
    motion = _make_motion(
        rng,
        duration_s,
        static_s,
        yaw_sweep_deg,
        tilt_deg,
        saturation,
        math.radians(spin_peak_dps),
    )

    # IMU time base: jittering steps, unix-like start
    n_est = int(duration_s * rate_hz * 1.5) + 10
    steps = rng.uniform(0.6, 1.4, n_est) / rate_hz
    t_rel = np.concatenate([[0.0], np.cumsum(steps)])
    t_rel = t_rel[t_rel <= duration_s]
    t0 = START_UNIX + float(np.round(rng.uniform(0, 1e6), 6))
    ts = t0 + t_rel
    n = t_rel.shape[0]

    q_true = motion.quat(t_rel)
    w_true = motion.omega_body(t_rel)
    g_world = np.array([0.0, 0.0, 1.0])
    f_world = g_world + (motion.lin_acc_world(t_rel) if lin_acc else 0.0)
    a_true = quat.rotate(quat.conjugate(q_true), f_world)

    gb = np.asarray(calib.gyro_bias) + rng.uniform(
        -gyro_bias_offset_counts, gyro_bias_offset_counts, 3
    )
    if gyro_bias_walk > 0:
        # separate stream: the other draws (and hence trajectories, noise) do not change
        wrng = np.random.default_rng(seed + 31337)
        steps_b = wrng.normal(0.0, 1.0, (n, 3)) * np.sqrt(np.diff(t_rel, prepend=0.0))[:, None]
        bias_drift = gyro_bias_walk * np.cumsum(steps_b, axis=0)
    else:
        bias_drift = np.zeros((n, 3))
    counts = calib.counts_from_si(w_true + bias_drift, a_true, gyro_bias=gb)
    gch, ach = list(calib.gyro_channels), list(calib.acc_channels)
    counts[:, gch] += rng.normal(0.0, gyro_noise_counts, (n, 3))
    counts[:, ach] += rng.normal(0.0, acc_noise_counts, (n, 3))
    # gyro amplifier range: zero-rate +- gyro_range_dps
    lim = math.radians(gyro_range_dps) / np.abs(np.asarray(calib.gyro_scale))
    gyro_c = counts[:, gch]
    sat = (gyro_c > gb + lim) | (gyro_c < gb - lim)
    counts[:, gch] = np.clip(gyro_c, gb - lim, gb + lim)
    bias_all = np.empty(6)
    bias_all[ach] = calib.acc_bias
    bias_all[gch] = gb
    counts = _quantise(counts, bias_all < 0)
    counts[:, gch] = np.clip(counts[:, gch], np.floor(gb - lim), np.ceil(gb + lim))
    sat |= (counts[:, gch] <= 0) | (counts[:, gch] >= 1023) | (counts[:, gch] <= -1023)
    if saturation_mode == "hold" and sat.any():
        # like the shared sets: while over range (and hold_s after), all three gyro outputs
        # freeze near a level a few counts above zero-rate, alternating between two counts
        over = sat.any(axis=1)
        held = over.copy()
        for a, b in _runs(over):
            held[a : int(np.searchsorted(t_rel, t_rel[b - 1] + hold_s, side="right"))] = True
        level = gb + np.asarray(HOLD_OFFSET_COUNTS)
        hrng = np.random.default_rng(seed + 104729)
        counts[np.ix_(held, gch)] = np.floor(level) + (
            hrng.random((int(held.sum()), 3)) < (level - np.floor(level))
        )
        sat = sat | held[:, None]
    elif saturation_mode not in ("hold", "clip"):
        raise DataError(
            "synthetic", f"saturation_mode must be 'hold' or 'clip': {saturation_mode!r}"
        )
    raw = RawImu(source=f"synthetic(seed={seed})/imu", ts=ts, counts=counts)

    # VICON: regular frames, starting slightly before / after the IMU
    v_start = rng.uniform(-0.4, 0.4)
    v_stop = duration_s + rng.uniform(-0.4, 0.4)
    tv_true = v_start + np.arange(0.0, v_stop - v_start, 1.0 / vicon_rate_hz)
    qv = motion.quat(tv_true)
    if vicon_noise_deg > 0:
        qv = quat.multiply(
            qv,
            quat.from_rotvec(rng.normal(0, math.radians(vicon_noise_deg), (tv_true.shape[0], 3))),
        )
    Rv = quat.to_matrix(qv)
    valid = np.ones(tv_true.shape[0], bool)
    lo_i = int(np.searchsorted(tv_true, static_s + 1.0))
    for _ in range(vicon_dropouts):
        if tv_true.shape[0] - lo_i < 20:
            break
        a = int(rng.integers(lo_i, tv_true.shape[0] - 15))
        valid[a : a + int(rng.integers(2, 13))] = False
    Rv[~valid] = np.nan
    tv_written = t0 + tv_true + vicon_clock_offset_s
    if vicon_ts_jitter_s > 0:
        tv_written = tv_written + rng.uniform(
            -vicon_ts_jitter_s, vicon_ts_jitter_s, tv_written.shape[0]
        )
        # sorted (the association frame <-> stamp shifts by a few ms, as in the real files),
        # ties broken so the stamps stay strictly increasing
        tv_written = np.sort(tv_written) + np.arange(tv_written.shape[0]) * 1e-7
    vicon = Vicon(
        source=f"synthetic(seed={seed})/vicon",
        ts=tv_written[valid],
        rots=Rv[valid],
        n_dropped=int((~valid).sum()),
    )

    camera = None
    if with_camera:
        from core.panorama.render import render_camera_frames

        tc = np.arange(camera_start_s, cam_end_s, 1.0 / camera_rate_hz)
        tc = tc + rng.uniform(-0.003, 0.003, tc.shape[0])
        world = load_world_image(world_name)
        R_bc = effects.R_body_cam
        t_mid = tc - effects.delay_s  # IMU-clock time of the middle of each exposure
        Rc = quat.to_matrix(motion.quat(t_mid)) @ R_bc
        sub = None
        if effects.exposure_s > 0:
            sub = _exposure_rotations(motion, t_mid, effects.exposure_s, R_bc)
        lv = effects.levels(tc)
        # fill the course's (H, W, 3, K) layout through a (K, H, W, 3) view
        probe = render_camera_frames(
            world, Rc[:1], rng=np.random.default_rng(0), exposure_jitter=0.0, noise_std=0.0
        )
        h, w = probe.shape[1:3]
        store = np.empty((h, w, 3, tc.shape[0]), dtype=np.uint8)
        view = np.moveaxis(store, -1, 0)
        render_camera_frames(
            world, Rc, rng=np.random.default_rng(seed + 7919), out=view, progress=progress,
            exposure_R=sub,
            gain=lv["gain"] if effects.low_texture else None,
            defocus_px=lv["defocus_px"] if effects.low_texture else None,
            noise_scale=lv["noise_scale"] if effects.low_texture else None,
        )
        camera = Camera(source=f"synthetic(seed={seed})/cam", ts=t0 + tc, frames=view)

    nominal_gb = np.asarray(calib.gyro_bias)
    return SyntheticRig(
        raw_imu=raw,
        vicon=vicon,
        camera=camera,
        truth=Trajectory(ts=ts, quat=q_true),
        calibration=calib,
        gyro_bias_counts=gb,
        gyro_bias_rad_s=(gb - nominal_gb) * np.asarray(calib.gyro_scale),
        truth_gyro=w_true,
        truth_acc=a_true,
        gyro_saturated=sat,
        static_samples=int(np.searchsorted(t_rel, static_s)),
        static_s=float(static_s),
        vicon_raw_ts=tv_written,
        vicon_raw_rots=Rv,
        vicon_clock_offset_s=float(vicon_clock_offset_s),
        world_image=world_name,
        seed=int(seed),
        motion=motion,
        gyro_bias_drift=bias_drift,
        camera_time_offset_s=effects.time_offset_s,
        R_body_cam=effects.R_body_cam,
        camera_effects=effects,
    )


# --------------------------------------------------------------------------------------------
# Writing the course layout


def rig_paths(out_dir: str | os.PathLike[str], name: str = "1") -> dict[str, Path]:
    """Files :func:`write_rig` writes: ``imu``, ``vicon``, ``cam``, ``cam_truth`` -> path
    (``cam_truth`` is ``cam/cam<name>.truth.json``, the camera's true delay / misalignment /
    exposure; the course loaders ignore it)."""
    d = Path(out_dir)
    return {
        "imu": d / "imu" / f"imuRaw{name}.p",
        "vicon": d / "vicon" / f"viconRot{name}.p",
        "cam": d / "cam" / f"cam{name}.p",
        "cam_truth": d / "cam" / f"cam{name}.truth.json",
    }


def _write_bytes(path: Path, data: bytes, force: bool) -> None:
    try:
        from core.io import atomic_write_bytes
    except ImportError:  # core.io not available: same semantics here
        atomic_write_bytes = None
    if atomic_write_bytes is not None:
        atomic_write_bytes(path, data, force=force)
        return
    if path.exists() and not force:
        raise OutputExistsError(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_rig(
    rig: SyntheticRig, out_dir: str | os.PathLike[str], name: str = "1", *, force: bool = False
) -> dict[str, Path]:
    """Write the rig in the course layout under ``out_dir``; returns the written paths.

    ``imu/imuRaw<name>.p``: (7, N) float64 (unix time, six raw channels);
    ``vicon/viconRot<name>.p``: dict ``rots`` (3, 3, M) float64 with NaN dropouts, ``ts`` (1, M);
    ``cam/cam<name>.p`` (only with a camera): dict ``cam`` (H, W, 3, K) uint8, ``ts`` (1, K);
    ``cam/cam<name>.truth.json`` (only with a camera): what the course file cannot hold, the
    camera's truth (seed, world image, ``time_offset_s``, ``R_body_cam``, exposure, low-texture
    windows in seconds from the first IMU sample, VICON clock offset); read it back with
    :func:`read_camera_truth`.
    Pickle protocol 2 of plain numpy arrays and dicts. Refuses to overwrite any existing file
    unless ``force`` (checked for all files before anything is written).
    """
    paths = rig_paths(out_dir, name)
    if rig.camera is None:
        paths.pop("cam")
        paths.pop("cam_truth")
    if not force:
        for p in paths.values():
            if p.exists():
                raise OutputExistsError(p)
    for p in paths.values():
        p.parent.mkdir(parents=True, exist_ok=True)
    imu = np.vstack([rig.raw_imu.ts[None, :], rig.raw_imu.counts.T]).astype(np.float64)
    _write_bytes(paths["imu"], pickle.dumps(np.ascontiguousarray(imu), protocol=2), force)
    vic = {
        "rots": np.ascontiguousarray(np.moveaxis(rig.vicon_raw_rots, 0, -1)),
        "ts": rig.vicon_raw_ts[None, :].astype(np.float64),
    }
    _write_bytes(paths["vicon"], pickle.dumps(vic, protocol=2), force)
    if rig.camera is not None:
        frames = rig.camera.frames
        base = frames.base if frames.base is not None else None
        cam = (
            base
            if isinstance(base, np.ndarray) and base.shape == frames.shape[1:] + frames.shape[:1]
            else np.ascontiguousarray(np.moveaxis(frames, 0, -1))
        )
        data = {"cam": cam, "ts": rig.camera.ts[None, :].astype(np.float64)}
        _write_bytes(paths["cam"], pickle.dumps(data, protocol=4), force)
        truth = {
            "seed": rig.seed,
            "world_image": rig.world_image,
            "imu_t0": float(rig.raw_imu.ts[0]),
            "vicon_clock_offset_s": rig.vicon_clock_offset_s,
            **rig.camera_effects.to_json(),
        }
        _write_bytes(paths["cam_truth"], (json.dumps(truth, indent=1) + "\n").encode(), force)
    return paths


def read_camera_truth(path: str | os.PathLike[str]) -> tuple[CameraEffects, dict]:
    """Read a ``cam<name>.truth.json`` written by :func:`write_rig`: the camera effects (with
    ``time_offset_s`` / ``R_body_cam``) and the whole JSON dict. DataError if unreadable."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise DataError(p, f"cannot read the camera truth: {err}") from err
    if not isinstance(d, dict):
        raise DataError(p, "camera truth is not a JSON object")
    return CameraEffects.from_json(d), d
