"""Type aliases shared by the ``core`` modules (one place, imported everywhere).

They document shapes and conventions; they do not check them at run time.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeAlias

if TYPE_CHECKING:  # pragma: no cover - only for type checkers
    import jax
    import numpy as np

    #: A numpy or JAX array (the quaternion and cost maths accept either).
    Array: TypeAlias = np.ndarray | jax.Array
else:
    # At run time the alias stays permissive, so that importing it never imports JAX.
    Array: TypeAlias = Any

#: Unit quaternion(s), Hamilton convention, scalar first ``(w, x, y, z)``, shape ``(..., 4)``,
#: rotating body-frame vectors into the world frame (``v_world = q v_body q^-1``).
Quat: TypeAlias = Array

#: Three floats, one per body axis (x forward, y left, z up), e.g. a scale or a bias.
Vec3: TypeAlias = tuple[float, float, float]

#: Three integer indices, one per body axis, e.g. the raw ADC channel of each axis.
Idx3: TypeAlias = tuple[int, int, int]
