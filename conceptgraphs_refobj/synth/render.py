"""Headless CPU rendering with Open3D's RaycastingScene: depth, per-pixel object ids, shaded RGB.

Camera convention as in Replica's `traj.txt` (and OpenCV): camera-to-world poses, camera
x right, y down, z forward. Default intrinsics are Replica's camera (1200 x 680,
fx = fy = 600, cx = 599.5, cy = 339.5, depth PNG scale 6553.5), the values used by
NICE-SLAM's and ConceptGraphs' Replica dataset configs.
"""

from __future__ import annotations

import numpy as np

from ..domain import Camera


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) of a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


class Renderer:
    """Ray casts a triangle mesh with per-face object ids and per-vertex colours."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, face_ids: np.ndarray,
                 vertex_colors: np.ndarray | None = None):
        import open3d as o3d

        self._o3d = o3d
        self.face_ids = np.asarray(face_ids, np.int64)
        self.scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.asarray(verts, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
        self.scene.add_triangles(mesh)
        faces = np.asarray(faces, np.int64)
        if vertex_colors is None:
            vertex_colors = np.full((len(verts), 3), 160, np.uint8)
        self.face_colors = np.asarray(vertex_colors, float)[faces].mean(axis=1) / 255.0

    def render(self, cam: Camera, T_world_cam: np.ndarray, light=(0.3, -0.5, 0.8)):
        """(depth in metres (H,W) float32, object id (H,W) int64 with -1 = nothing, rgb (H,W,3) uint8)."""
        o3d = self._o3d
        extr = np.linalg.inv(T_world_cam)
        # Open3D casts through (u + 0.5, v + 0.5); Replica's intrinsics put pixel centres at integers
        K = cam.K.copy()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        rays = self.scene.create_rays_pinhole(
            intrinsic_matrix=o3d.core.Tensor(K), extrinsic_matrix=o3d.core.Tensor(extr),
            width_px=cam.width, height_px=cam.height)
        ans = self.scene.cast_rays(rays)
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        normals = ans["primitive_normals"].numpy()
        dirs = rays.numpy()[..., 3:]
        hit = np.isfinite(t_hit)
        depth = np.where(hit, t_hit * (dirs @ T_world_cam[:3, 2]), 0.0).astype(np.float32)
        valid = hit & (prim >= 0) & (prim < len(self.face_ids))
        obj = np.where(valid, self.face_ids[np.clip(prim, 0, len(self.face_ids) - 1)], -1)
        light = np.asarray(light, float) / np.linalg.norm(light)
        shade = 0.35 + 0.65 * np.abs(normals @ light)
        base = self.face_colors[np.clip(prim, 0, len(self.face_colors) - 1)]
        rgb = np.where(valid[..., None], base * shade[..., None], 0.0)
        return depth, obj, (np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def trajectory(scene_name: str, size, frames: int) -> list[np.ndarray]:
    """Camera-to-world poses at human height that cover the room incompletely, as a capture does."""
    W, D, H = size
    s = np.linspace(0.0, 1.0, frames, endpoint=False)
    poses = []
    if scene_name == "room0_like":
        # a loop around the middle of the room, looking inwards: backs of wall-side furniture unseen
        for u in s:
            a = 2 * np.pi * u
            eye = np.array([0.33 * W * np.cos(a), 0.3 * D * np.sin(a), 1.5 + 0.05 * np.sin(6 * a)])
            target = np.array([-0.25 * W * np.cos(a + 0.4), -0.25 * D * np.sin(a + 0.4), 0.5])
            poses.append(look_at(eye, target))
    else:
        # walking along one wall, looking across and down: table tops seen, chair legs under it not
        for u in s:
            x = (-0.35 + 0.7 * u) * W
            eye = np.array([x, -D / 2 + 0.5, 1.65])
            target = np.array([0.6 * x + 0.3 * np.sin(4 * np.pi * u), 0.6, 0.3])
            poses.append(look_at(eye, target))
    return poses
