"""Camera-aided orientation: camera frames correct the IMU-only orientation (mostly yaw).

See docs/vision.md. Pipeline: ORB features per frame (:mod:`.features`) -> IMU-guided pair
selection with loop closures (:mod:`.pairs`) -> rotation-only relative rotations
(:mod:`.relative`) -> camera-IMU time offset and camera-to-body rotation (:mod:`.calib`) ->
rotation averaging over the frames and priors back into the IMU smoother (:mod:`.fusion`) ->
ground-truth-free acceptance (:mod:`.guard`); :func:`refine_with_camera` runs it all.
"""
