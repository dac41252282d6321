"""A trimesh model of the rig: a circuit board with a camera body looking along body +x.

Body frame (project convention): x forward (the camera's optical axis), y left, z up. The model
is centred on the IMU (the body origin) and is about 0.6 scene units long, so it sits next to
axes of length 0.5.
"""

from __future__ import annotations

import numpy as np
import trimesh

#: RGB colours of the three orientation sources; the plots and the legend use the same ones.
COLORS: dict[str, tuple[int, int, int]] = {
    "estimate": (230, 120, 20),  # orange
    "vicon": (40, 160, 70),  # green
    "integration": (70, 110, 220),  # blue
}


def hex_color(rgb: tuple[int, int, int]) -> str:
    """``(r, g, b)`` 0-255 -> ``"#rrggbb"`` (for uPlot strokes and the HTML legend)."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _colored(mesh: trimesh.Trimesh, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
    mesh.visual.face_colors = np.array([*rgb, 255], dtype=np.uint8)
    return mesh


def make_rig_mesh(tint: tuple[int, int, int] = COLORS["estimate"]) -> trimesh.Trimesh:
    """The rig as one coloured mesh, in the body frame.

    Parts: a flat board (the IMU PCB, tinted with ``tint`` so the three sources are told apart),
    a dark camera body on its front edge and a lens cylinder pointing along +x.
    """
    board = _colored(trimesh.creation.box(extents=(0.5, 0.36, 0.03)), tint)
    body = trimesh.creation.box(extents=(0.14, 0.18, 0.14))
    body.apply_translation((0.25 + 0.07, 0.0, 0.07))
    _colored(body, (45, 45, 50))
    lens = trimesh.creation.cylinder(radius=0.05, height=0.08, sections=24)
    # trimesh cylinders run along z: turn +z onto +x.
    lens.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    lens.apply_translation((0.25 + 0.14 + 0.04, 0.0, 0.07))
    _colored(lens, (20, 20, 20))
    # A small "up" marker on the board (+z side) so a flipped rig is visible at a glance.
    nub = _colored(trimesh.creation.box(extents=(0.06, 0.06, 0.04)), (240, 240, 240))
    nub.apply_translation((-0.15, 0.0, 0.035))
    return trimesh.util.concatenate([board, body, lens, nub])
