"""Training samples from ``changedet preprocess``: what the service computes, read back from disk.

``preprocess.json`` (written by ``src/preprocess.rs``) lists every paired live frame with the files of its
warped reference, uncertainty, validity (``seen``) and attention grid in both polarities; the live frame and
its ground-truth mask stay in the simulator data set the manifest names. The alignment uncertainty and the
validity are read too: the service thresholds prob · (1 − u) or prob alone, and sets both to 0 where the
warped reference has no content, so the validation threshold is chosen on the same scores
(``train_detector.pixel_metrics``). Images are stored as uint8 and converted per batch, so a few thousand
samples fit in memory.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.nn import functional as F

from .sim import Dataset

FORMAT_VERSION = 3
POLARITIES = ("inliers", "unexplained", "disagreement", "none")


@dataclass
class StoredSample:
    live: torch.Tensor  # [3,H,W] uint8, model input size
    reference: torch.Tensor  # [3,H,W] uint8, warped, model input size
    attention: torch.Tensor  # [1,h,w] float 0/1
    mask: torch.Tensor  # [H,W] int64, 1 = changed
    run: str
    domain: str
    certainty: torch.Tensor  # [H,W] uint8, 255·(1 − alignment uncertainty): what the service multiplies in
    seen: torch.Tensor  # [H,W] bool, where the warped reference has content: the service scores 0 elsewhere


def _resize_u8(image: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of an 8-bit [H,W,C] image to [C,h,w], or of an [H,W] one to [h,w], kept as uint8."""
    planes = image[..., None] if image.ndim == 2 else image
    t = torch.from_numpy(np.ascontiguousarray(planes)).permute(2, 0, 1)[None].float()
    out = F.interpolate(t, size=size, mode="bilinear", align_corners=False)[0].round().clamp(0, 255).to(torch.uint8)
    return out[0] if image.ndim == 2 else out


def _resize_mask(mask: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    t = torch.from_numpy(mask.astype(np.float32))[None, None]
    return F.interpolate(t, size=size, mode="nearest")[0, 0].long()


def load_samples(
    root: Path, domains: list[str], polarity: str, size: tuple[int, int], attention_grid: tuple[int, int]
) -> tuple[list[StoredSample], dict]:
    """Every preprocessed frame of ``domains``, resized to the model's ``size`` (height, width); attention in
    ``polarity`` (``none`` gives all ones, the baseline without attention)."""
    if polarity not in POLARITIES:
        raise ValueError(f"polarity must be one of {POLARITIES}, got {polarity!r}")
    manifest = json.loads((root / "preprocess.json").read_text())
    if manifest.get("format_version") != FORMAT_VERSION:
        found = manifest.get("format_version")
        raise ValueError(f"{root}: preprocess format {found!r}, this reader knows {FORMAT_VERSION}")
    dataset = Dataset.load(manifest["dataset"])
    frames = {(f.domain, f.run, f.index): f for d in dataset.domains.values() for r in d.runs for f in r.frames}
    samples = []
    for rec in manifest["frames"]:
        if rec["domain"] not in domains:
            continue
        frame = frames[(rec["domain"], rec["run"], rec["index"])]
        warped = np.asarray(Image.open(root / rec["warped"]).convert("RGB"))
        if polarity == "none":
            attention = torch.ones(1, *attention_grid)
        else:
            grid = np.asarray(Image.open(root / rec[f"attention_{polarity}"]).convert("L")) > 127
            if grid.shape != attention_grid:
                raise ValueError(f"{rec[f'attention_{polarity}']}: grid {grid.shape}, the model takes {attention_grid}")
            attention = torch.from_numpy(grid.astype(np.float32))[None]
        samples.append(
            StoredSample(
                live=_resize_u8(frame.rgb(), size),
                reference=_resize_u8(warped, size),
                attention=attention,
                mask=_resize_mask(frame.mask(), size),
                run=rec["run"],
                domain=rec["domain"],
                certainty=_resize_u8(255 - np.asarray(Image.open(root / rec["uncertainty"]).convert("L")), size),
                seen=_resize_mask(np.asarray(Image.open(root / rec["seen"]).convert("L")) > 127, size).bool(),
            )
        )
    return samples, manifest


def detector_samples(
    model: Path, meta: dict[str, str], root: Path, domains: list[str]
) -> tuple[list[StoredSample], dict]:
    """The samples of a preprocess output as the exported change detector ``model`` (metadata ``meta``)
    takes them (its input size, attention grid and polarity); stops with a message when ``model`` is not a
    change detector or the output has no frames of ``domains``."""
    if meta.get("changedet.kind") != "change_detector":
        raise SystemExit(f"{model} is not a change detector (changedet.kind = {meta.get('changedet.kind')!r})")
    size = (int(meta["changedet.input_height"]), int(meta["changedet.input_width"]))
    grid = tuple(int(v) for v in meta["changedet.attention_grid"].split("x"))
    samples, manifest = load_samples(root, domains, meta["changedet.polarity"], size, grid)
    if not samples:
        raise SystemExit(f"{root} has no frames of {domains}")
    return samples, manifest


def certainty(samples: list[StoredSample]) -> torch.Tensor:
    """[N,H,W] in [0,1]: 1 − the alignment uncertainty, the factor the service multiplies the probability by."""
    return torch.stack([s.certainty for s in samples]).float() / 255.0


def seen(samples: list[StoredSample]) -> torch.Tensor:
    """[N,H,W] bool: where the warped reference has content, the only pixels the service can call changed."""
    return torch.stack([s.seen for s in samples])


def collate(samples: list[StoredSample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.stack([s.live for s in samples]).float() / 255.0,
        torch.stack([s.reference for s in samples]).float() / 255.0,
        torch.stack([s.attention for s in samples]),
        torch.stack([s.mask for s in samples]),
    )
