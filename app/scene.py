"""The 3D scene: world grid (z up), the rig rotating with the estimate, VICON and integration.

Scene tree::

    /grid                    world xy grid, z up
    /world                   world axes at the origin
    /estimate                frame (wxyz = estimate at the current time)
    /estimate/rig/...        rig model (orange board, camera body, lens)
    /estimate/camera         camera frustum showing the current camera image
    /vicon, /vicon/rig       VICON (green)      } beside the estimate, or overlaid on it
    /integration, .../rig    integration (blue) }  ("Overlay frames")
    /panorama                the panorama being stitched, textured on an inside-out sphere
                             (cylinder for the cylindrical projection) centred on the rig

Handles are created once and updated (``wxyz``, ``position``, ``visible``, ``image``).
"""

from __future__ import annotations

import numpy as np
import viser

from app.rig_model import COLORS, make_rig_parts
from core import quaternion as Q

#: Radius of the panorama sphere / cylinder, scene units (the rig is ~0.6 long).
SPHERE_RADIUS = 3.0
#: Width of the sphere's texture, pixels (a reduced copy of the panorama).
SPHERE_TEXTURE_WIDTH = 1024

#: Display names of the three sources (legend, labels, plot series).
NAMES: dict[str, str] = {"estimate": "Estimate (PGD)", "vicon": "VICON",
                         "integration": "Plain integration"}

#: Positions when shown side by side (world y is left).
BESIDE: dict[str, tuple[float, float, float]] = {
    "estimate": (0.0, 0.0, 0.0), "vicon": (0.0, 1.1, 0.0), "integration": (0.0, -1.1, 0.0),
}

#: Camera -> body rotation of the frustum. viser frustums use OpenCV axes (+z forward, +x
#: right, +y down); the rig's camera looks along body +x with image right = body -y and image
#: up = body +z, so the camera axes in body coordinates are x_c = -y_b, y_c = -z_b, z_c = x_b.
CAM_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class SceneView:
    """Owns the scene handles and moves them to the poses it is given."""

    def __init__(self, server: viser.ViserServer, hfov_deg: float = 60.0,
                 vfov_deg: float = 45.0) -> None:
        self.server = server
        scene = server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=5.0, height=5.0, plane="xy", cell_size=0.25,
                       section_size=1.0, position=(0.0, 0.0, -0.5))
        scene.add_frame("/world", axes_length=0.25, axes_radius=0.01, position=(-0.9, 0, -0.5))
        scene.add_label("/world/label", "world (z up)", position=(0.0, 0.0, 0.3))
        self.frames: dict[str, viser.FrameHandle] = {}
        self.rigs: dict[str, viser.FrameHandle] = {}
        self.labels: dict[str, viser.LabelHandle] = {}
        for name, pos in BESIDE.items():
            self.frames[name] = scene.add_frame(
                f"/{name}", axes_length=0.45, axes_radius=0.012, origin_radius=0.05,
                origin_color=COLORS[name], position=pos,
            )
            self.rigs[name] = scene.add_frame(f"/{name}/rig", show_axes=False)
            for part in make_rig_parts(COLORS[name]):
                scene.add_mesh_simple(f"/{name}/rig/{part.name}", part.vertices, part.faces,
                                      color=part.color, flat_shading=True)
            self.labels[name] = scene.add_label(f"/{name}/label", NAMES[name],
                                                position=(0.0, 0.0, 0.35))
        self.frustum = scene.add_camera_frustum(
            "/estimate/camera", fov=float(np.radians(vfov_deg)),
            aspect=float(np.tan(np.radians(hfov_deg) / 2) / np.tan(np.radians(vfov_deg) / 2)),
            scale=0.2, color=COLORS["estimate"], wxyz=Q.from_matrix(CAM_IN_BODY),
            position=(0.47, 0.0, 0.07), image=np.zeros((24, 32, 3), np.uint8),
            format="jpeg", jpeg_quality=80,
        )
        self.frame_index = -1
        self.sphere: viser.GlbHandle | None = None
        self.sphere_visible = True
        self.sphere_texture: np.ndarray | None = None  # last texture sent (RGB uint8)
        self.sphere_projection = ""
        self.sphere_updates = 0
        self.overlay = False
        self.show = {"estimate": True, "vicon": True, "integration": True}
        self.available = {"estimate": True, "vicon": True, "integration": True}

    def set_layout(self, overlay: bool) -> None:
        """Side by side, or every frame at the origin (only the estimate's rig mesh shown)."""
        self.overlay = bool(overlay)
        with self.server.atomic():
            for name, frame in self.frames.items():
                frame.position = (0.0, 0.0, 0.0) if self.overlay else BESIDE[name]
                self.rigs[name].visible = name == "estimate" or not self.overlay
                self.labels[name].visible = not self.overlay or name == "estimate"
        self._apply_visibility()

    def set_shown(self, name: str, shown: bool) -> None:
        self.show[name] = bool(shown)
        self._apply_visibility()

    def _apply_visibility(self) -> None:
        for name, frame in self.frames.items():
            frame.visible = self.show[name] and self.available[name]

    def set_poses(self, poses: dict[str, np.ndarray | None]) -> None:
        """wxyz per source; None hides the source (e.g. no VICON at that time)."""
        with self.server.atomic():
            for name, q in poses.items():
                ok = q is not None and bool(np.isfinite(q).all())
                self.available[name] = ok
                if ok:
                    self.frames[name].wxyz = np.asarray(q, dtype=np.float64)
            self._apply_visibility()

    def set_camera_image(self, index: int, frame: np.ndarray | None) -> None:
        """Show camera frame ``index`` on the frustum (re-encoded only when it changes)."""
        if frame is None:
            self.frustum.visible = False
            self.frame_index = -1
            return
        self.frustum.visible = True
        if index != self.frame_index:
            self.frustum.image = np.ascontiguousarray(frame)
            self.frame_index = index  # after the image: readers see a consistent pair

    def set_camera_fov(self, hfov_deg: float, vfov_deg: float) -> None:
        self.frustum.fov = float(np.radians(vfov_deg))
        self.frustum.aspect = float(np.tan(np.radians(hfov_deg) / 2)
                                    / np.tan(np.radians(vfov_deg) / 2))

    # ------------------------------------------------------------------ panorama sphere
    def set_panorama_texture(self, rgb: np.ndarray | None, projection: str) -> None:
        """Show ``rgb`` (h, w, 3) uint8, the panorama in ``projection``, on its surface.

        The mesh (:func:`core.panorama.surface.projection_surface`: uv = the projection's own
        texel of each vertex direction) is sent as a GLB with the texture as a JPEG, marked
        unlit (``KHR_materials_unlit``: the panorama's own colours, and cheap to draw: a lit
        PBR sphere filling the view made software WebGL ~20x slower), replacing the previous
        node. None removes it.
        """
        if rgb is None:
            if self.sphere is not None:
                self.sphere.remove()
                self.sphere = None
            self.sphere_texture = None
            return
        import io

        import trimesh
        from PIL import Image

        from core.panorama import make_projection
        from core.panorama.surface import projection_surface

        h, w = rgb.shape[:2]
        mesh = projection_surface(make_projection(projection, w, h), radius=SPHERE_RADIUS)
        buf = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(rgb[..., :3])).save(buf, format="JPEG", quality=80)
        tex = Image.open(io.BytesIO(buf.getvalue()))
        mat = trimesh.visual.material.PBRMaterial(baseColorTexture=tex, metallicFactor=0.0,
                                                  roughnessFactor=1.0)
        tm = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False,
                             visual=trimesh.visual.TextureVisuals(uv=mesh.uv, material=mat))
        out = io.BytesIO()
        tm.export(out, file_type="glb")
        self.sphere = self.server.scene.add_glb(
            "/panorama", unlit_glb(out.getvalue()), visible=self.sphere_visible,
            cast_shadow=False, receive_shadow=False)
        self.sphere_texture = np.ascontiguousarray(rgb[..., :3])
        self.sphere_projection = projection
        self.sphere_updates += 1

    def set_sphere_visible(self, visible: bool) -> None:
        self.sphere_visible = bool(visible)
        if self.sphere is not None:
            self.sphere.visible = self.sphere_visible

    def set_estimate_label(self, name: str) -> None:
        """Name the estimate that drives the rig model (the "Estimate" dropdown)."""
        self.labels["estimate"].text = f"Estimate ({name})"


def unlit_glb(glb: bytes) -> bytes:
    """``glb`` with every material marked ``KHR_materials_unlit`` (three.js then draws it
    with a basic material: texture colours as they are, no lighting)."""
    import json
    import struct

    n_json = struct.unpack("<I", glb[12:16])[0]
    gltf = json.loads(glb[20:20 + n_json])
    rest = glb[20 + n_json:]
    for mat in gltf.get("materials", []):
        mat.setdefault("extensions", {})["KHR_materials_unlit"] = {}
    used = gltf.setdefault("extensionsUsed", [])
    if "KHR_materials_unlit" not in used:
        used.append("KHR_materials_unlit")
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)  # chunks are 4-byte aligned, JSON padded with spaces
    body = struct.pack("<I4s", len(js), b"JSON") + js + rest
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body
