"""imu-panorama estimation core: loading, calibration, orientation estimation, evaluation, panorama.

Conventions used everywhere in this package (see ``docs/ARCHITECTURE.md``; the type aliases
that name them are in :mod:`core.hints`):

* Quaternions are Hamilton, scalar first ``(w, x, y, z)``, unit norm, body -> world
  (``v_world = q v_body q^-1``); arrays are ``(N, 4)``, rotation matrices ``(N, 3, 3)``.
* Body frame: x forward (camera optical axis), y left, z up. World frame: z up.
* Units: seconds, rad/s, accelerations in g (``+1 g`` along the body axis that points up at
  rest: ``a = R^T [0, 0, 1]``), angles reported in degrees.

``core`` never imports ``app``, viser or the CLI.
"""

from core.errors import DataError, EstimationError, ImuPanoramaError

__all__ = ["DataError", "EstimationError", "ImuPanoramaError"]
