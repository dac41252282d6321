"""Camera-aided orientation: camera frames correct the IMU-only orientation (mostly yaw).

See docs/vision.md. Pipeline: ORB features per frame (:mod:`.features`) -> IMU-guided pair
selection with loop closures (:mod:`.pairs`) -> rotation-only relative rotations
(:mod:`.relative`) -> camera-IMU time offset and camera-to-body rotation (:mod:`.calib`) ->
rotation averaging over the frames and priors back into the IMU smoother (:mod:`.fusion`) ->
ground-truth-free acceptance (:mod:`.guard`); :func:`refine_with_camera` runs it all.
"""

from .calib import CalibParams, CalibResult, estimate_calibration
from .camera_estimate import (
    BASE_METHOD,
    CAMERA_METHOD,
    CameraAidedEstimate,
    camera_aided_estimate,
)
from .features import FeatureParams, FeatureSet, detect_features
from .fusion import FusionParams
from .guard import GuardParams, GuardVerdict, check_refinement
from .pairs import PairParams, select_pairs
from .refine import REPORT_KEYS, CameraRefinement, RefineParams, refine_with_camera
from .relative import MatchParams, PairRotation

__all__ = [
    "BASE_METHOD", "CAMERA_METHOD", "CameraAidedEstimate", "camera_aided_estimate",
    "REPORT_KEYS", "CalibParams", "CalibResult", "CameraRefinement", "FeatureParams",
    "FeatureSet", "FusionParams", "GuardParams", "GuardVerdict", "MatchParams", "PairParams",
    "PairRotation", "RefineParams", "check_refinement", "detect_features",
    "estimate_calibration", "refine_with_camera", "select_pairs",
]
