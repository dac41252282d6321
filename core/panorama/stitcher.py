"""Incremental panorama stitcher (inverse mapping per frame footprint).

``Stitcher(projection, camera, blend).add(frame, R)`` places one camera frame with its body ->
world rotation ``R`` (3, 3) on the panorama; :meth:`Stitcher.image` returns the RGBA panorama so
far (alpha = coverage), at any moment.

Design (see docs/panorama.md): for every frame only its *footprint* in the panorama is visited.
The footprint's bounding box comes from the frame's border rays (unwrapped in longitude, so it
may wrap around lon = +-pi and is then split in two boxes; if a pole is inside the view the box
spans all columns up to that pole). For the pixels of the box the frame coordinates ``(u, v)``
of ``R^T d_w`` are evaluated exactly on a coarse grid (every 4 panorama pixels, using the
separable grid ``d_w = (cos lat cos lon, cos lat sin lon, sin lat)``) and upsampled bilinearly
(error ~0.01 frame pixel). The frame is then sampled bilinearly with ``cv2.remap``: with
``blend="last"`` directly into the panorama (``BORDER_TRANSPARENT``: pixels the frame does not
see stay untouched, the 1 px fringe is blended with what is there), with
``blend="mean"`` as premultiplied ``(w r, w g, w b, w)`` added to float accumulators, ``w``
the tent weight ``(1-|x|)(1-|y|)`` of the distance from the frame centre. Inverse mapping
leaves no holes by construction; memory is the panorama plus one frame footprint.

A batch stitch (:func:`core.panorama.pipeline.stitch`) with ``blend="last"`` passes an
overwrite plan (:mod:`core.panorama.visibility`) to :meth:`Stitcher.prepare`, so each frame
writes only what no later frame repaints completely: the same panorama, bit for bit, for a
fraction of the sampling.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from core.errors import DataError

from .camera import Camera, PinholeCamera
from .projection import TWO_PI, Equirectangular, Projection
from .regions import Box as Box
from .regions import OverwritePlan

BLENDS = ("last", "mean")
EXPOSURES = ("none", "match")

#: border samples per image edge used to bound a frame's footprint
_BORDER_N = 32
#: footprint safety margin, panorama pixels
_MARGIN_PX = 2
#: remap maps are evaluated exactly on a grid of at most this spacing (degrees, for a camera
#: of ~277 px focal length; scaled by 1/sqrt(focal)) and upsampled: error ~0.01 frame px
#: (4 panorama px at 1920 px wide for the default 277.1 px camera; 0.75 gave 3.998 -> 3 px)
_MAP_STEP_DEG = 0.76
#: directions further off the optical axis than 80 degrees are never sampled
_COS_MAX_OFF_AXIS = math.cos(math.radians(80.0))
_SENTINEL = -1.0e6
#: coarse grid samples kept beyond the panorama on each side
_GRID_PAD = 3
#: ``blend="mean"`` with exposure matching: relative weight of a sample that touches a clipped
#: source pixel (a channel at 255). On the embedded rig's frames (5 % exposure jitter, 14 % of
#: the world above 240) this lifts the PSNR from 38.5 to 45.2 dB (docs/panorama.md).
SATURATED_WEIGHT = 1e-3


@dataclass(frozen=True)
class CoarseMaps:
    """Frame coordinates on the coarse global grid around one footprint box (see
    :meth:`Stitcher.coarse_maps`): ``u``, ``v`` (jr, jc) float32 frame column and row at
    panorama pixels ``S j + S/2`` (``S`` = map step) for global grid indices ``j`` from
    ``jr0`` (rows) and ``jc0`` (columns); ``box`` the panorama pixels they cover."""

    box: Box
    u: np.ndarray
    v: np.ndarray
    jr0: int
    jc0: int


@dataclass(frozen=True)
class Prepared:
    """The geometry of one frame (see :meth:`Stitcher.prepare`): per footprint part, its coarse
    maps and the boxes to write (the whole part, or with an overwrite plan only what later
    frames do not repaint). ``outside``: the footprint lies outside the projection."""

    parts: list[tuple[CoarseMaps, list[Box]]]
    outside: bool = False
    #: per part and box the upsampled maps, if :meth:`Stitcher.prepare` was given a slot
    maps: list[list[tuple[np.ndarray, np.ndarray]]] | None = None


class Stitcher:
    """Incremental stitcher: ``add(frame, R)``, ``image()``, ``coverage``, ``preview()``.

    Args:
        projection: :class:`Equirectangular` (default 1920x960) or :class:`Cylindrical`.
        camera: :class:`PinholeCamera` (default) or :class:`AngularCamera`; frames must be
            ``(camera.height, camera.width, 3)`` uint8 RGB.
        blend: ``"last"`` (the last frame wins, bilinear sample) or ``"mean"`` (weighted mean,
            weight falls linearly to 0 at the frame border, so seams soften).
        exposure: ``"none"`` or ``"match"``: scale each frame by the least-squares gain that
            matches it to the panorama over their overlap (auto-exposure differences). The
            panorama is held at the first frame's exposure and output (:meth:`image`,
            :meth:`preview`) at the frames' geometric-mean exposure, ``exp(-mean log g_k)``
            times the held values (:attr:`output_gain`), since a single frame's exposure may
            be off by the full jitter. With ``blend="mean"`` the gain is applied in float (a
            brightened frame does not clip) and a sample touching a clipped source pixel (a
            channel at 255, which only says "at least this bright") is weighted by
            ``SATURATED_WEIGHT``: any unclipped view of the spot dominates, a spot only ever
            seen clipped stays covered. Costs one or two extra samplings per frame.

    Thread safety: one writer at a time (the app's worker thread); ``image()`` / ``preview()``
    may be called between ``add`` calls from the same thread or under the caller's lock.
    """

    def __init__(self, projection: Projection | None = None, camera: Camera | None = None,
                 blend: str = "last", exposure: str = "none") -> None:
        if blend not in BLENDS:
            raise ValueError(f"unknown blend {blend!r} (one of {', '.join(BLENDS)})")
        if exposure not in EXPOSURES:
            raise ValueError(f"unknown exposure mode {exposure!r} (one of {', '.join(EXPOSURES)})")
        self.exposure = exposure
        self.projection: Projection = projection if projection is not None else Equirectangular()
        self.camera: Camera = camera if camera is not None else PinholeCamera()
        self.blend = blend
        P = self.projection
        self.height, self.width = P.height, P.width
        self._row_sr = P.row_solid_angle()
        self._border = self.camera.border_rays(_BORDER_N)
        if np.min(self._border[:, 0]) < math.cos(math.radians(70.0)):
            raise ValueError("camera field of view too wide: border rays must lie within 70 "
                             "degrees of the optical axis")
        b = self._border
        self._border_step = float(np.max(np.arccos(np.clip(
            np.sum(b * np.roll(b, -1, axis=0), axis=1), -1.0, 1.0))))
        h, w = self.camera.height, self.camera.width
        self._buffers: dict[str, np.ndarray] = {}
        focal = self.camera.width / 2.0 / math.tan(math.radians(self.camera.hfov_deg) / 2.0)
        step = math.radians(_MAP_STEP_DEG) * math.sqrt(277.0 / focal)
        #: map grid step in panorama pixels (1 = exact maps)
        self.map_step = max(1, int(step / (2.0 * math.pi / P.width)))
        S, o = self.map_step, _GRID_PAD
        lat = P.row_to_lat(S * (np.arange(-o, P.height // S + o + 1)) + S / 2.0)
        lon = P.col_to_lon(S * (np.arange(-o, P.width // S + o + 1)) + S / 2.0)
        # float32 grid tables (frame coordinates of a few hundred px: float32 rounding is
        # ~1e-4 px, far below the upsampling error; half the memory traffic)
        self._cl, self._sl = np.cos(lat).astype(np.float32), np.sin(lat).astype(np.float32)
        self._co, self._si = np.cos(lon).astype(np.float32), np.sin(lon).astype(np.float32)
        self._src = np.empty((h, w, 4), dtype=np.uint8)
        self._src[..., 3] = 255
        if blend == "mean":
            self._weight = self.camera.centre_weight()
            self._weight4 = np.repeat(self._weight[..., None], 4, axis=2)
            # premultiplied (w r, w g, w b, 255 w): the source alpha is 255
            self._srcf = np.empty((h, w, 4), dtype=np.float32)
        self.reset()

    # --- state -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear the panorama (keeps geometry and buffers)."""
        if self.blend == "last":
            self._rgba = np.zeros((self.height, self.width, 4), dtype=np.uint8)
        else:
            self._acc = np.zeros((self.height, self.width, 4), dtype=np.float32)
        self.frames_added = 0
        self.frames_outside = 0
        #: per added frame, the exposure gain applied (1 without exposure matching)
        self.gains: list[float] = []
        self._coverage: float | None = 0.0

    @property
    def coverage(self) -> float:
        """Fraction of the whole sphere (4 pi sr) covered so far, in [0, 1]."""
        if self._coverage is None:
            mask = self.coverage_mask()
            per_row = np.count_nonzero(mask, axis=1)
            self._coverage = float(per_row @ self._row_sr / (4.0 * math.pi))
        return self._coverage

    def coverage_mask(self) -> np.ndarray:
        """(H, W) bool, True where at least one frame contributed."""
        if self.blend == "last":
            return self._rgba[..., 3] > 0
        return self._acc[..., 3] > 0

    # --- adding frames ---------------------------------------------------------------------
    def add(self, frame: np.ndarray, R: np.ndarray) -> bool:
        """Place one frame ``(h, w, 3)`` uint8 RGB seen with rotation ``R`` body -> world.

        Returns False if the frame's footprint lies outside the projection (e.g. a cylindrical
        panorama and a camera looking straight up); such frames count in ``frames_outside``.
        """
        return self.add_prepared(frame, self.prepare(R))

    def prepare(self, R: np.ndarray, plan: OverwritePlan | None = None, k: int = 0,
                slot: int | None = None) -> Prepared:
        """The geometry of one frame (footprint boxes and coarse maps) without touching the
        panorama, for :meth:`add_prepared`. Without ``slot`` it uses no shared buffers, so a
        helper thread can prepare frame k+1 while frame k is sampled.

        Args:
            R: (3, 3) rotation body -> world.
            plan: batch overwrite plan (:mod:`core.panorama.visibility`, blend ``last`` with
                no exposure matching only): keep only the parts of the footprint that no
                later frame repaints.
            k: the frame's index in the plan's frame sequence.
            slot: also upsample the maps, into buffers of this slot number (a helper thread
                alternates two slots; the maps stay valid until the slot is reused).
        """
        R = _check_rotation(R)
        if plan is not None and (self.blend != "last" or self.exposure != "none"):
            raise ValueError("an overwrite plan needs blend='last' and exposure='none'")
        boxes = self.footprint(R)
        if not boxes:
            return Prepared([], outside=True)
        Rt = R.T
        parts = []
        for bx in boxes:
            if plan is None:
                parts.append((self.coarse_maps(Rt, bx), [bx]))
                continue
            regions = plan.regions(k, bx)
            if regions:
                union = Box(min(b.r0 for b in regions), max(b.r1 for b in regions),
                            min(b.c0 for b in regions), max(b.c1 for b in regions))
                parts.append((self.coarse_maps(Rt, union), regions))
        if slot is None:
            return Prepared(parts)
        return Prepared(parts, maps=[[self.upsample(cm, f"slot{slot}.{i}.{j}", b)
                                      for j, b in enumerate(boxes)]
                                     for i, (cm, boxes) in enumerate(parts)])

    def add_prepared(self, frame: np.ndarray, prepared: Prepared) -> bool:
        """:meth:`add` with the geometry from :meth:`prepare`."""
        frame = self._check(frame)
        if prepared.outside:
            self.frames_outside += 1
            return False
        if not prepared.parts:  # everything this frame sees is repainted later (plan)
            self.gains.append(1.0)
            self.frames_added += 1
            return True
        cv2.cvtColor(frame, cv2.COLOR_RGB2RGBA, dst=self._src)
        match = self.exposure == "match" and self.frames_added > 0
        writes = self._writes(prepared, materialise=match)
        g = 1.0
        if match:
            writes = list(writes)
            g = self._match_gain(writes)
            if self.blend == "last":  # uint8 panorama: the gain is applied (and clips) here
                _scale_rgb(self._src, g)
        self.gains.append(g)
        if self.blend == "mean":
            # cv2 rather than numpy: same float32 products, half the time (and no GIL)
            cv2.multiply(self._src, self._weight4, dst=self._srcf, dtype=cv2.CV_32F)
            if g != 1.0:  # in float: a brightened frame does not clip in the accumulators
                cv2.multiply(self._srcf, (g, g, g, 1.0), dst=self._srcf)
        clipped = self._clipped(frame) \
            if self.blend == "mean" and self.exposure == "match" else None
        for bx, (mx, my) in writes:
            if self.blend == "last":
                # BORDER_TRANSPARENT: pixels the frame does not see stay untouched; in the 1 px
                # fringe around the frame cv2 blends the frame with the existing panorama
                # (antialiased edges; over empty panorama this gives premultiplied colour with
                # partial alpha, which image() converts to straight alpha).
                cv2.remap(self._src, mx, my, cv2.INTER_LINEAR,
                          dst=self._rgba[bx.r0:bx.r1, bx.c0:bx.c1],
                          borderMode=cv2.BORDER_TRANSPARENT)
            else:
                warped = self._buffer("warp", (bx.r1 - bx.r0, bx.c1 - bx.c0, 4))
                cv2.remap(self._srcf, mx, my, cv2.INTER_LINEAR, dst=warped,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                if clipped is not None:
                    # samples touching a clipped pixel: the whole sample is down-weighted (a
                    # per-pixel weight would bias samples straddling a clipping boundary)
                    hit = cv2.remap(clipped, mx, my, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                    warped[hit > 0] *= np.float32(SATURATED_WEIGHT)
                view = self._acc[bx.r0:bx.r1, bx.c0:bx.c1]
                cv2.add(view, warped, dst=view)
        self.frames_added += 1
        self._coverage = None
        return True

    def _clipped(self, frame: np.ndarray) -> np.ndarray | None:
        """(h, w) uint8, 255 where a channel of the original frame (before any exposure gain)
        is 255, or None if nothing is clipped."""
        unclipped = cv2.inRange(frame, (0, 0, 0), (254, 254, 254))  # 255 = no channel at 255
        if cv2.countNonZero(unclipped) == unclipped.size:
            return None
        return cv2.bitwise_not(unclipped)

    def _writes(self, prepared: Prepared, materialise: bool
                ) -> Iterator[tuple[Box, tuple[np.ndarray, np.ndarray]]]:
        """``(box, maps)`` of every box to write; maps from the slot or upsampled here (into
        one reused buffer, or one per part if the caller keeps them all: ``materialise``)."""
        for i, (cm, boxes) in enumerate(prepared.parts):
            for j, bx in enumerate(boxes):
                if prepared.maps is not None:
                    yield bx, prepared.maps[i][j]
                else:
                    yield bx, self.upsample(cm, f"map{i}.{j}" if materialise else "map", bx)

    def _match_gain(self, parts: list[tuple[Box, tuple[np.ndarray, np.ndarray]]],
                    step: int = 3) -> float:
        """Least-squares gain ``<p, n> / <n, n>`` of the (already converted) frame against the
        panorama over their overlap, on every ``step``-th pixel; values >= 250 (clipped) are
        left out; 1 if the overlap is too small. Clamped to [0.5, 2]. (Weighting the pixels by
        the panorama's accumulated weight was tried: -0.4 to +0.6 dB on four synthetic
        sequences, so not kept.)"""
        num = den = 0.0
        count = 0
        for bx, m in parts:
            mx = np.ascontiguousarray(m[0][::step, ::step])
            my = np.ascontiguousarray(m[1][::step, ::step])
            new = cv2.remap(self._src, mx, my, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            if self.blend == "last":
                old = self._rgba[bx.r0:bx.r1:step, bx.c0:bx.c1:step]
                ok = (new[..., 3] == 255) & (old[..., 3] == 255)
                p = old[ok, :3].astype(np.float32)
            else:
                acc = self._acc[bx.r0:bx.r1:step, bx.c0:bx.c1:step]
                ok = (new[..., 3] == 255) & (acc[..., 3] > 0.05 * 255)
                p = acc[ok, :3] / acc[ok, 3:4] * np.float32(255.0)
            n = new[ok, :3].astype(np.float32)
            keep = (p < 250) & (n < 250) & (n > 5)
            p, n = p[keep], n[keep]
            num += float(p @ n)
            den += float(n @ n)
            count += p.size
        if count < 300 or den <= 0:
            return 1.0
        return float(min(2.0, max(0.5, num / den)))

    def warp(self, frame: np.ndarray, R: np.ndarray) -> list[tuple[Box, np.ndarray]]:
        """The frame resampled on its footprint, without touching the panorama.

        Returns ``[(box, rgba)]`` with ``rgba`` (r1-r0, c1-c0, 4) uint8, alpha 255 where the
        frame sees the pixel (bilinear sample fully inside the frame), 0 elsewhere.
        """
        frame = self._check(frame, R)
        Rt = np.asarray(R, dtype=np.float64).T
        cv2.cvtColor(frame, cv2.COLOR_RGB2RGBA, dst=self._src)
        out = []
        for bx in self.footprint(R):
            dst = np.zeros((bx.r1 - bx.r0, bx.c1 - bx.c0, 4), dtype=np.uint8)
            mx, my = self.upsample(self.coarse_maps(Rt, bx), "warpmap")
            cv2.remap(self._src, mx, my, cv2.INTER_LINEAR, dst=dst,
                      borderMode=cv2.BORDER_TRANSPARENT)
            out.append((bx, dst))
        return out

    def _check(self, frame: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        h, w = self.camera.height, self.camera.width
        if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
            raise DataError("frame", f"expected ({h}, {w}, 3) uint8 for the camera model, got "
                            f"{frame.shape} {frame.dtype}")
        if R is not None:
            _check_rotation(R)
        if not frame.flags.c_contiguous:
            frame = np.ascontiguousarray(frame)  # one frame, never the whole stack
        return frame

    # --- geometry --------------------------------------------------------------------------
    def footprint(self, R: np.ndarray) -> list[Box]:
        """Boxes of panorama pixels that may see the frame with rotation ``R`` (a superset of
        the footprint; at most two boxes, split at the lon = +-pi seam)."""
        P = self.projection
        R = np.asarray(R, dtype=np.float64)
        # longitude of the optical axis; border longitudes are taken relative to it (a view
        # that does not contain a pole spans less than 180 deg of longitude around its axis)
        lon_axis = math.atan2(R[1, 0], R[0, 0]) if abs(R[2, 0]) < 0.999999 else 0.0
        ca, sa = math.cos(lon_axis), math.sin(lon_axis)
        Rz = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])
        b = self._border @ (Rz @ R).T  # world border rays, rotated by -lon_axis about z
        z = b[:, 2]
        lat_min = math.asin(max(-1.0, min(1.0, float(z.min()))))
        lat_max = math.asin(max(-1.0, min(1.0, float(z.max()))))
        step = self._border_step
        bulge = step * step / 8.0 + _MARGIN_PX * 2.0 * math.pi / P.width
        # a pole inside the view (or too close to the border samples): R^T (0, 0, +-1) = +-R[2]
        north, south = self._sees(R[2]), self._sees(-R[2])
        near_lat = math.pi / 2 - 3.0 * step
        if north or lat_max > near_lat:
            lat_lo, lat_hi, pole = lat_min - bulge, math.pi / 2, True
        elif south or lat_min < -near_lat:
            lat_lo, lat_hi, pole = -math.pi / 2, lat_max + bulge, True
        else:
            lat_lo, lat_hi, pole = lat_min - bulge, lat_max + bulge, False
        lat_lo = max(lat_lo, -P.max_lat)
        lat_hi = min(lat_hi, P.max_lat)
        if lat_lo >= lat_hi:
            return []
        r0 = max(0, math.floor(float(P.lat_to_row(lat_hi))) - 1)
        r1 = min(P.height, math.ceil(float(P.lat_to_row(lat_lo))) + 1)
        if r1 <= r0:
            return []
        if pole:
            return [Box(r0, r1, 0, P.width)]
        lon = np.arctan2(b[:, 1], b[:, 0])
        lon_lo = lon_axis + float(lon.min())
        lon_hi = lon_axis + float(lon.max())
        cos_max = max(math.cos(max(abs(lat_lo), abs(lat_hi))), 1e-3)
        lon_margin = bulge / cos_max
        w = P.width
        c0 = math.floor(w * (0.5 - (lon_hi + lon_margin) / TWO_PI)) - 1
        c1 = math.ceil(w * (0.5 - (lon_lo - lon_margin) / TWO_PI)) + 1
        if c1 - c0 >= w:
            return [Box(r0, r1, 0, w)]
        c0m = c0 % w
        c1m = c0m + (c1 - c0)
        if c1m <= w:
            return [Box(r0, r1, c0m, c1m)]
        return [Box(r0, r1, c0m, w), Box(r0, r1, 0, c1m - w)]

    def _sees(self, d: np.ndarray) -> bool:
        """Whether body direction ``d`` projects into the image (1 px tolerance)."""
        if d[0] <= 1e-12:
            return False
        cam = self.camera
        if isinstance(cam, PinholeCamera):
            u = cam.cx - cam.fx * d[1] / d[0]
            v = cam.cy - cam.fy * d[2] / d[0]
        else:
            uu, vv, _ = cam.project(d)
            u, v = float(uu), float(vv)
        return -1.0 <= u <= cam.width and -1.0 <= v <= cam.height

    def maps(self, Rt: np.ndarray, bx: Box, buffer: str = "map") -> np.ndarray:
        """``cv2.remap`` map ``(r1-r0, c1-c0, 2)`` float32 of frame (column, row) for a box.

        ``Rt`` is ``R^T`` (world -> body). The camera projection is evaluated exactly on a
        coarse grid (:meth:`coarse_maps`: every ``map_step`` panorama pixels on a fixed global
        grid, extended one step beyond the box) and upsampled bilinearly (:meth:`upsample`);
        the map is smooth, so this is accurate to ~0.01 frame pixels (tested) at a fraction of
        the cost. Directions more than 80 degrees off the optical axis get a sentinel far
        outside the frame, so they (and cells mixing them with valid samples) are never
        sampled.
        """
        mx, my = self.upsample(self.coarse_maps(Rt, bx), buffer)
        return np.stack([mx, my], axis=-1)

    def coarse_maps(self, Rt: np.ndarray, bx: Box) -> CoarseMaps:
        """Frame (column, row) of the coarse global grid samples around box ``bx`` for
        ``Rt = R^T`` (world -> body); fresh arrays (thread-safe)."""
        S = self.map_step
        # coarse samples on the global grid (centres at S j + S/2), one step beyond the box
        jr0, jr1 = bx.r0 // S - 1, -(-bx.r1 // S) + 1
        jc0, jc1 = bx.c0 // S - 1, -(-bx.c1 // S) + 1
        jr, jc = jr1 - jr0 + 1, jc1 - jc0 + 1
        o = _GRID_PAD
        cam = self.camera
        u = np.empty((jr, jc), dtype=np.float32)
        v = np.empty((jr, jc), dtype=np.float32)
        cl, sl = self._cl[jr0 + o:jr1 + 1 + o], self._sl[jr0 + o:jr1 + 1 + o]
        co, si = self._co[jc0 + o:jc1 + 1 + o], self._si[jc0 + o:jc1 + 1 + o]
        if isinstance(cam, PinholeCamera):
            # rows of M: numerators u x, v x and x of the pinhole projection of R^T d_w;
            # each is cos(lat) (m0 cos lon + m1 sin lon) + sin(lat) m2 (separable grid)
            M = np.array([[cam.cx, -cam.fx, 0.0], [cam.cy, 0.0, -cam.fy], [1.0, 0.0, 0.0]]) @ Rt
            M = M.astype(np.float32)
            B = M[:, 0:1] * co + M[:, 1:2] * si  # (3, jc)
            P = np.multiply.outer(cl, B)  # (jr, 3, jc)
            P += np.multiply.outer(sl, M[:, 2])[:, :, None]
            x = P[:, 2]
            bad = x < _COS_MAX_OFF_AXIS
            any_bad = bool(bad.any())
            if any_bad:
                x[bad] = 1.0
            inv = 1.0 / x
            np.multiply(P[:, 0], inv, out=u)
            np.multiply(P[:, 1], inv, out=v)
        else:  # any other camera model: its own projection of R^T d_w, in float32
            m = Rt.astype(np.float32)
            d = np.empty((jr, jc, 3), dtype=np.float32)
            for a in range(3):
                d[..., a] = cl[:, None] * (m[a, 0] * co + m[a, 1] * si) + sl[:, None] * m[a, 2]
            bad = d[..., 0] < _COS_MAX_OFF_AXIS
            any_bad = bool(bad.any())
            if any_bad:
                d[bad] = (1.0, 0.0, 0.0)
            u[...], v[...], _ = cam.project(d)
        if any_bad:
            u[bad] = _SENTINEL
            v[bad] = _SENTINEL
        return CoarseMaps(bx, u, v, jr0, jc0)

    def upsample(self, cm: CoarseMaps, buffer: str = "map",
                 box: Box | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Full-resolution maps of ``box`` (default ``cm.box``; must lie inside it): two
        ``(r1-r0, c1-c0)`` float32 planes (frame column, row), bilinear upsampling of the part
        of ``cm`` around the box. The grid is global, so the values do not depend on which
        coarse block they come from. Views of reused buffers named after ``buffer`` (valid
        until the next call with the same name; one thread)."""
        S = self.map_step
        bx = cm.box if box is None else box
        hh, ww = bx.r1 - bx.r0, bx.c1 - bx.c0
        if S == 1:  # coarse sample j is pixel j: views of the coarse arrays, no buffer
            rows = slice(bx.r0 - cm.jr0, bx.r1 - cm.jr0)
            cols = slice(bx.c0 - cm.jc0, bx.c1 - cm.jc0)
            return cm.u[rows, cols], cm.v[rows, cols]
        jr0, jr1 = bx.r0 // S - 1, -(-bx.r1 // S) + 1
        jc0, jc1 = bx.c0 // S - 1, -(-bx.c1 // S) + 1
        rows = slice(jr0 - cm.jr0, jr1 - cm.jr0 + 1)
        cols = slice(jc0 - cm.jc0, jc1 - cm.jc0 + 1)
        jr, jc = jr1 - jr0 + 1, jc1 - jc0 + 1
        dr, dc = bx.r0 - S * jr0, bx.c0 - S * jc0
        out = []
        for name, plane in (("x", cm.u), ("y", cm.v)):
            buf = self._buffer(f"{buffer}.{name}", (jr * S, jc * S))
            cv2.resize(plane[rows, cols], (jc * S, jr * S), dst=buf,
                       interpolation=cv2.INTER_LINEAR)
            out.append(buf[dr:dr + hh, dc:dc + ww])
        return out[0], out[1]

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A reusable contiguous float32 work array of ``shape`` (grown on demand): fresh
        large allocations per frame would cost page faults comparable to the work itself."""
        n = math.prod(shape)
        flat = self._buffers.get(name)
        if flat is None or flat.size < n:
            flat = np.empty(max(n, 1 << 16), dtype=np.float32)
            self._buffers[name] = flat
        return flat[:n].reshape(shape)

    def exact_maps(self, Rt: np.ndarray, bx: Box) -> tuple[np.ndarray, np.ndarray]:
        """Exact per-pixel maps (reference for :meth:`maps`; NaN behind the camera)."""
        P = self.projection
        rows, cols = np.mgrid[bx.r0:bx.r1, bx.c0:bx.c1] + 0.5
        d = P.from_pixel(cols, rows) @ Rt.T
        u, v, _ = self.camera.project(d)
        return u.astype(np.float32), v.astype(np.float32)

    # --- output ----------------------------------------------------------------------------
    @property
    def output_gain(self) -> float:
        """Factor from the held panorama to the output: 1, or with ``exposure="match"``
        ``exp(-mean log g_k)`` of the gains applied so far (frame k's exposure times ``g_k``
        is the first frame's exposure, so this brings the output to their geometric mean)."""
        if self.exposure != "match" or not self.gains:
            return 1.0
        return float(np.exp(-np.mean(np.log(self.gains))))

    def image(self) -> np.ndarray:
        """The panorama so far, ``(H, W, 4)`` uint8 RGBA, alpha 255 where covered, else 0."""
        if self.blend == "last":
            return _scale_rgb(_unpremultiply_fringe(self._rgba.copy()), self.output_gain)
        return _resolve_mean(self._acc, self.output_gain)

    def preview(self, max_width: int = 960) -> np.ndarray:
        """Downscaled panorama ``(h, w, 4)`` uint8 RGBA (area averaging), ``w <= max_width``.

        Cheap enough for a live view (a few ms at 1920x960): the mean blend is resolved on
        downscaled accumulators.
        """
        if max_width >= self.width:
            return self.image()
        w = max(1, int(max_width))
        h = max(1, round(self.height * w / self.width))
        if self.blend == "last":
            small = cv2.resize(self._rgba, (w, h), interpolation=cv2.INTER_AREA)
            return _scale_rgb(_unpremultiply_fringe(small), self.output_gain)
        acc = cv2.resize(self._acc, (w, h), interpolation=cv2.INTER_AREA)
        return _resolve_mean(acc, self.output_gain)


def _check_rotation(R: np.ndarray) -> np.ndarray:
    """``R`` as float64 (3, 3); DataError unless finite and a rotation (R^T R = I, det 1)."""
    if np.shape(R) != (3, 3):
        raise DataError("rotation", f"expected a finite (3, 3) matrix, got {np.shape(R)}")
    Rf = np.asarray(R, dtype=np.float64)
    # on 9 Python floats: numpy's per-call overhead would dominate (this runs per frame)
    (a, b, c), (d, e, f), (g, h, i) = Rf.tolist()
    if not all(map(math.isfinite, (a, b, c, d, e, f, g, h, i))):
        raise DataError("rotation", f"expected a finite (3, 3) matrix, got {np.shape(R)}")
    gram = (a * a + d * d + g * g - 1.0, b * b + e * e + h * h - 1.0, c * c + f * f + i * i - 1.0,
            a * b + d * e + g * h, a * c + d * f + g * i, b * c + e * f + h * i)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if max(map(abs, gram)) > 1e-3 or det <= 0:
        raise DataError("rotation", "not a rotation matrix (R^T R != I or det R <= 0)")
    return Rf


def _unpremultiply_fringe(rgba: np.ndarray) -> np.ndarray:
    """Straight alpha for the partially covered fringe (0 < alpha < 255), in place."""
    a = rgba[..., 3]
    fringe = (a > 0) & (a < 255)
    if fringe.any():
        px = rgba[fringe].astype(np.float32)
        px[:, :3] *= 255.0 / px[:, 3:4]
        rgba[fringe] = np.clip(px + 0.5, 0, 255).astype(np.uint8)
    return rgba


def _scale_rgb(rgba: np.ndarray, gain: float) -> np.ndarray:
    """RGB times ``gain`` (rounded, clipped to 255) in place; alpha unchanged."""
    if gain != 1.0:
        lut = np.empty((1, 256, 4), np.uint8)
        lut[0, :, :3] = np.clip(np.arange(256) * gain + 0.5, 0, 255)[:, None]
        lut[0, :, 3] = np.arange(256)
        cv2.LUT(rgba, lut, dst=rgba)
    return rgba


def _resolve_mean(acc: np.ndarray, gain: float = 1.0) -> np.ndarray:
    wsum = acc[..., 3]
    out = np.empty(acc.shape, dtype=np.uint8)
    covered = wsum > 0
    inv = np.float32(255.0 * gain) / np.where(covered, wsum, np.float32(1.0))
    rgb = acc[..., :3] * inv[..., None] + np.float32(0.5)
    np.clip(rgb, 0, 255, out=rgb)
    out[..., :3] = rgb
    out[..., 3] = covered * np.uint8(255)
    return out
