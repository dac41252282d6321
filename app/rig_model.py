"""A mesh model of the rig: a circuit board with a camera body looking along body +x.

Body frame (project convention): x forward (the camera's optical axis), y left, z up. The model
is centred on the IMU (the body origin) and is about 0.6 scene units long, so it sits next to
axes of length 0.5.

The parts are plain numpy vertex / face arrays (one colour each, shown with viser's
``add_mesh_simple``): building them takes microseconds, where importing trimesh for four boxes
and a cylinder cost 0.6-1 s of the app's start-up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: RGB colours of the three orientation sources; the plots and the legend use the same ones.
COLORS: dict[str, tuple[int, int, int]] = {
    "estimate": (230, 120, 20),  # orange
    "vicon": (40, 160, 70),  # green
    "integration": (70, 110, 220),  # blue
}


def hex_color(rgb: tuple[int, int, int]) -> str:
    """``(r, g, b)`` 0-255 -> ``"#rrggbb"`` (for uPlot strokes and the HTML legend)."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


@dataclass(frozen=True)
class MeshPart:
    """One single-coloured part of the rig, in the body frame.

    Attributes:
        name: scene-node name of the part.
        vertices: (V, 3) float32 positions, scene units, body frame.
        faces: (F, 3) uint32 vertex indices, counter-clockwise seen from outside.
        color: RGB 0-255.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]


def box(extents: tuple[float, float, float], centre: tuple[float, float, float]
        ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8, 3) and outward-facing triangles (12, 3) of an axis-aligned box."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    vertices = corners * np.asarray(extents) + np.asarray(centre)
    # corner index = 4 * (x > 0) + 2 * (y > 0) + (z > 0)
    faces = np.array([
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ])
    return vertices.astype(np.float32), faces.astype(np.uint32)


def cylinder_x(radius: float, length: float, centre: tuple[float, float, float],
               sections: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along body x: vertices (2 * sections + 2, 3), faces (4 * sections, 3)."""
    a = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1) * radius  # (y, z)
    back = np.column_stack([np.full(sections, -length / 2), ring])
    front = np.column_stack([np.full(sections, length / 2), ring])
    caps = np.array([[-length / 2, 0.0, 0.0], [length / 2, 0.0, 0.0]])
    vertices = np.vstack([back, front, caps]) + np.asarray(centre)
    i = np.arange(sections)
    j = (i + 1) % sections
    c_back, c_front = 2 * sections, 2 * sections + 1
    side = np.vstack([np.column_stack([i, i + sections, j + sections]),
                      np.column_stack([i, j + sections, j])])
    cap_back = np.column_stack([np.full(sections, c_back), j, i])
    cap_front = np.column_stack([np.full(sections, c_front), i + sections, j + sections])
    faces = np.vstack([side[:, ::-1], cap_back, cap_front])  # counter-clockwise from outside
    return vertices.astype(np.float32), faces.astype(np.uint32)


def make_rig_parts(tint: tuple[int, int, int] = COLORS["estimate"]) -> tuple[MeshPart, ...]:
    """The rig's parts, in the body frame.

    A flat board (the IMU PCB, tinted with ``tint`` so the three sources are told apart), a dark
    camera body on its front edge, a lens cylinder pointing along +x, and a small white "up"
    marker on the board's +z side so a flipped rig is visible at a glance.
    """
    return (
        MeshPart("board", *box((0.5, 0.36, 0.03), (0.0, 0.0, 0.0)), tint),
        MeshPart("camera", *box((0.14, 0.18, 0.14), (0.25 + 0.07, 0.0, 0.07)), (45, 45, 50)),
        MeshPart("lens", *cylinder_x(0.05, 0.08, (0.25 + 0.14 + 0.04, 0.0, 0.07)),
                 (20, 20, 20)),
        MeshPart("up", *box((0.06, 0.06, 0.04), (-0.15, 0.0, 0.035)), (240, 240, 240)),
    )
