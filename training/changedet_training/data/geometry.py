"""Camera geometry of the simulator, in numpy: projection, back-projection, correspondences, flow.

Conventions are those of docs/sim-format.md: the camera sits ``height_m`` above the floor at the pose's
(x, y), looks along the yaw direction pitched down by ``pitch_rad``; camera axes are OpenCV's (x right,
y down, z forward); pixel column ``i`` has its centre at ``i + 0.5``; depth is camera z. Every
correspondence used for training and evaluation comes from here, with true poses and rendered depth.
"""

from __future__ import annotations

import numpy as np

from .sim import Camera, Pose

# Occlusion tolerance of the simulator's own ground-truth flow: depths agree within 2 % + 1 cm.
OCCLUSION_REL = 0.02
OCCLUSION_ABS_M = 0.01
MIN_Z_M = 0.05


def camera_frame(pose: Pose, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Optical centre C (3,) and rotation R (3×3, rows right/down/forward): camera = R (P − C)."""
    cy, sy = np.cos(pose.yaw), np.sin(pose.yaw)
    cp, sp = np.cos(camera.pitch_rad), np.sin(camera.pitch_rad)
    forward = np.array([cy * cp, sy * cp, -sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    return np.array([pose.x, pose.y, camera.height_m]), np.stack([right, down, forward])


def backproject(uv: np.ndarray, z: np.ndarray, pose: Pose, camera: Camera) -> np.ndarray:
    """Map points (N,3) of pixels ``uv`` (N,2, continuous coordinates) at camera depths ``z`` (N,)."""
    k = camera.intrinsics
    x = (uv[:, 0] - k.cx) / k.fx * z
    y = (uv[:, 1] - k.cy) / k.fy * z
    c, r = camera_frame(pose, camera)
    return c + np.stack([x, y, z], axis=1) @ r


def project(points: np.ndarray, pose: Pose, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N,2) and camera depths (N,) of map points (N,3)."""
    k = camera.intrinsics
    c, r = camera_frame(pose, camera)
    cam = (points - c) @ r.T
    z = cam[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([k.fx * cam[:, 0] / safe + k.cx, k.fy * cam[:, 1] / safe + k.cy], axis=1)
    return uv, z


def sample_nearest(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of ``image`` at the pixels containing ``uv``; callers mask out-of-image points."""
    h, w = image.shape[:2]
    i = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
    j = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
    return image[j, i]


def correspond(
    uv: np.ndarray,
    src_depth: np.ndarray,
    src_pose: Pose,
    dst_depth: np.ndarray,
    dst_pose: Pose,
    camera: Camera,
) -> tuple[np.ndarray, np.ndarray]:
    """Where source pixels ``uv`` (N,2) land in the destination frame, and whether that is trustworthy.

    Invalid: no source depth, behind the destination camera, outside its image, or occluded there (the
    destination depth at the landing pixel disagrees with the projected depth).
    """
    k = camera.intrinsics
    z_src = sample_nearest(src_depth, uv)
    points = backproject(uv, z_src, src_pose, camera)
    uv_dst, z_dst = project(points, dst_pose, camera)
    inside = (uv_dst[:, 0] >= 0) & (uv_dst[:, 0] < k.width) & (uv_dst[:, 1] >= 0) & (uv_dst[:, 1] < k.height)
    seen = sample_nearest(dst_depth, uv_dst)
    visible = np.abs(seen - z_dst) <= OCCLUSION_REL * z_dst + OCCLUSION_ABS_M
    valid = (z_src > 0) & (z_dst > MIN_Z_M) & inside & (seen > 0) & visible
    return uv_dst, valid


def grid_centres(width: int, height: int, stride: int) -> np.ndarray:
    """Centres (N,2) of the stride×stride cells, row-major, as continuous pixel coordinates."""
    xs = np.arange(width // stride) * stride + stride / 2
    ys = np.arange(height // stride) * stride + stride / 2
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def dense_flow(
    target_depth: np.ndarray, target_pose: Pose, source_depth: np.ndarray, source_pose: Pose, camera: Camera
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow H×W×2 (``source = target + flow``, pixels) and its validity H×W."""
    k = camera.intrinsics
    uv = grid_centres(k.width, k.height, 1)
    uv_src, valid = correspond(uv, target_depth, target_pose, source_depth, source_pose, camera)
    flow = (uv_src - uv).reshape(k.height, k.width, 2).astype(np.float32)
    return flow, valid.reshape(k.height, k.width)
