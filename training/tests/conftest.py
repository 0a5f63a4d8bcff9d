"""A tiny data set in the simulator's format, rendered here: a textured floor seen from three poses.

The floor is a plane, so depth is analytic and every correspondence can be checked exactly; the tests
do not need the Rust simulator.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

torch.set_num_threads(2)

WIDTH, HEIGHT = 192, 128
INTRINSICS = {"width": WIDTH, "height": HEIGHT, "fx": 160.0, "fy": 160.0, "cx": WIDTH / 2, "cy": HEIGHT / 2}
CAMERA_HEIGHT = 1.0
PITCH = math.radians(25.0)


def floor_view(x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """RGB (uint8) and depth (metres) of an infinite textured floor from pose (x, y, yaw)."""
    u, v = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    dx = (u - INTRINSICS["cx"]) / INTRINSICS["fx"]
    dy = (v - INTRINSICS["cy"]) / INTRINSICS["fy"]
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(PITCH), math.sin(PITCH)
    forward = np.array([cy * cp, sy * cp, -sp])
    right = np.array([sy, -cy, 0.0])
    down = np.cross(forward, right)
    ray = dx[..., None] * right + dy[..., None] * down + forward  # camera z = 1 along the ray
    t = CAMERA_HEIGHT / np.maximum(-ray[..., 2], 1e-6)
    px, py = x + t * ray[..., 0], y + t * ray[..., 1]
    pattern = (np.sin(px * 9.0) * np.cos(py * 7.0) + np.sin((px + 2 * py) * 3.1)) * 60 + 128
    rgb = np.stack([pattern, np.roll(pattern, 1, axis=0) * 0.8, 255 - pattern], -1).clip(0, 255)
    depth = np.where(t < 60, t, 0.0)
    return rgb.astype(np.uint8), depth


POSES = {
    "ref00": [(0.0, 0.0, 0.0), (0.15, 0.0, 0.0)],
    "live00": [(0.05, 0.03, 0.03), (0.12, -0.02, -0.02)],
    "live01": [(0.02, -0.03, 0.01)],
}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sim")
    runs = []
    for run, poses in POSES.items():
        frames = []
        for i, (x, y, yaw) in enumerate(poses):
            rgb, depth = floor_view(x, y, yaw)
            d = root / "flooring" / run
            for sub in ("rgb", "depth", "mask"):
                (d / sub).mkdir(parents=True, exist_ok=True)
            name = f"{i:06d}.png"
            Image.fromarray(rgb).save(d / "rgb" / name)
            Image.fromarray((depth * 1000).round().astype(np.uint16)).save(d / "depth" / name)
            frame = {
                "index": i,
                "pose": {"x": x, "y": y, "yaw": yaw},
                "slam_pose": {"x": x, "y": y, "yaw": yaw},
                "rgb": f"flooring/{run}/rgb/{name}",
                "depth": f"flooring/{run}/depth/{name}",
            }
            if run.startswith("live"):
                mask = np.zeros((HEIGHT, WIDTH), np.uint8)
                mask[80:100, 90:120] = 255
                Image.fromarray(mask).save(d / "mask" / name)
                frame["mask"] = f"flooring/{run}/mask/{name}"
                frame["changed_pixels"] = int((mask > 0).sum())
            frames.append(frame)
        runs.append({"id": run, "kind": "live" if run.startswith("live") else "reference", "frames": frames})
    manifest = {
        "format_version": 1,
        "generator": "tests",
        "seed": 7,
        "preset": "tiny",
        "config": {},
        "camera": {"intrinsics": INTRINSICS, "height_m": CAMERA_HEIGHT, "pitch_rad": PITCH},
        "domains": [{"domain": "flooring", "site_seed": 1, "runs": runs}],
    }
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root
