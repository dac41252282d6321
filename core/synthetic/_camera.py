"""Camera effects: what a hand-held webcam does to the rig's frames (seconds, degrees).

:class:`CameraEffects` holds them (a camera-IMU delay, a fixed camera-body misalignment
``R_body_cam``, an exposure time for motion blur, low-texture windows); :func:`camera_effects`
draws them per seed from a preset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core import quaternion as quat
from core.errors import DataError

#: ``camera_preset`` values of :func:`make_rig`.
CAMERA_PRESETS = ("webcam", "ideal")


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

