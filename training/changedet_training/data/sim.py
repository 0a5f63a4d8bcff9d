"""Reader of the ``changedet sim`` data set format (docs/sim-format.md, ``format_version`` 1).

Training reads the simulator's files directly, so the Python side must agree with the Rust side on every
convention (pose, camera axes, pixel centres, depth units). Those conventions live in ``geometry.py``;
this module only maps the manifest and the PNGs to arrays.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class Camera:
    intrinsics: Intrinsics
    height_m: float
    pitch_rad: float


@dataclass(frozen=True)
class Pose:
    """SE(2) pose in the map frame: metres and radians, yaw counter-clockwise from +x."""

    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Frame:
    root: Path
    domain: str
    run: str
    index: int
    pose: Pose
    slam_pose: Pose
    rgb_path: str
    depth_path: str
    mask_path: str | None

    def rgb(self) -> np.ndarray:
        """H×W×3 uint8."""
        return np.asarray(Image.open(self.root / self.rgb_path).convert("RGB"))

    def depth_m(self) -> np.ndarray:
        """H×W float32 camera depth (z) in metres; 0 where the renderer saw nothing."""
        mm = np.asarray(Image.open(self.root / self.depth_path), dtype=np.uint16)
        return mm.astype(np.float32) / 1000.0

    def mask(self) -> np.ndarray:
        """H×W bool change mask; all False for reference frames, which have no mask file."""
        if self.mask_path is None:
            h, w = self.depth_m().shape
            return np.zeros((h, w), dtype=bool)
        return np.asarray(Image.open(self.root / self.mask_path).convert("L")) > 127


@dataclass(frozen=True)
class Run:
    id: str
    kind: str  # "reference" or "live"
    frames: tuple[Frame, ...]


@dataclass(frozen=True)
class Domain:
    name: str
    runs: tuple[Run, ...]

    def runs_of(self, kind: str) -> list[Run]:
        return [r for r in self.runs if r.kind == kind]


@dataclass(frozen=True)
class Dataset:
    root: Path
    seed: int
    preset: str
    camera: Camera
    domains: dict[str, Domain]

    @staticmethod
    def load(root: str | Path) -> Dataset:
        """Read ``manifest.json``; refuses format versions this reader does not know."""
        root = Path(root)
        manifest = json.loads((root / "manifest.json").read_text())
        version = manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise ValueError(f"{root}: format_version {version!r}, this reader knows {FORMAT_VERSION}")
        cam = manifest["camera"]
        camera = Camera(Intrinsics(**cam["intrinsics"]), cam["height_m"], cam["pitch_rad"])
        domains = {}
        for d in manifest["domains"]:
            runs = []
            for r in d["runs"]:
                frames = tuple(
                    Frame(
                        root=root,
                        domain=d["domain"],
                        run=r["id"],
                        index=f["index"],
                        pose=Pose(**f["pose"]),
                        slam_pose=Pose(**f["slam_pose"]),
                        rgb_path=f["rgb"],
                        depth_path=f["depth"],
                        mask_path=f.get("mask"),
                    )
                    for f in r["frames"]
                )
                runs.append(Run(r["id"], r["kind"], frames))
            domains[d["domain"]] = Domain(d["domain"], tuple(runs))
        return Dataset(root, manifest.get("seed", 0), manifest.get("preset", ""), camera, domains)
