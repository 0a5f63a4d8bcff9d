"""Training samples for the change detector: (live, warped reference, attention, change mask).

The shipped detector must be trained on what serving computes (``changedet preprocess``: the Rust
warping and attention). Until that output exists, the only source here is the **development** one:
the nearest reference by true pose, warped onto the live frame with the simulator's ground-truth flow
(pixels without a valid correspondence are black), and an all-ones attention mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from .geometry import dense_flow
from .pairs import live_reference_pairs
from .patches import FrameCache, to_tensor
from .sim import Dataset, Frame


@dataclass
class Sample:
    live: torch.Tensor  # [3,H,W] in [0,1]
    reference: torch.Tensor  # [3,H,W], warped onto the live view
    attention: torch.Tensor  # [1,h,w] binary
    mask: torch.Tensor  # [H,W] int64, 1 = changed


def resample_by_flow(image: torch.Tensor, flow: np.ndarray) -> torch.Tensor:
    """[C,H,W] ``image`` sampled at every pixel + ``flow`` (H×W×2, pixels; bilinear, zero outside the image)."""
    h, w = flow.shape[:2]
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    f = torch.from_numpy(flow)
    grid = torch.stack([(xs + f[..., 0]) / w * 2 - 1, (ys + f[..., 1]) / h * 2 - 1], -1)
    return F.grid_sample(image[None], grid[None].float(), mode="bilinear", align_corners=False)[0]


def warp_with_gt_flow(live: Frame, ref: Frame, dataset: Dataset, cache: FrameCache) -> torch.Tensor:
    """Reference image resampled at ``live pixel + flow`` (bilinear), zero where the flow is invalid."""
    flow, valid = dense_flow(cache.depth(live), live.pose, cache.depth(ref), ref.pose, dataset.camera)
    return resample_by_flow(to_tensor(cache.rgb(ref)), flow) * torch.from_numpy(valid)[None].float()


def gt_flow_samples(
    dataset: Dataset, domains: list[str], runs: set[str] | None, size: tuple[int, int], attention_grid: tuple[int, int]
) -> list[Sample]:
    """Development samples for the live frames of ``domains`` (optionally only the named live runs),
    resized to the model's input ``size`` (height, width)."""
    cache = FrameCache()
    samples = []
    for name in domains:
        for live, ref in live_reference_pairs(dataset.domains[name]):
            if runs is not None and live.run not in runs:
                continue
            live_img = to_tensor(cache.rgb(live))[None]
            warped = warp_with_gt_flow(live, ref, dataset, cache)[None]
            mask = torch.from_numpy(cache.mask(live))[None, None].float()
            samples.append(
                Sample(
                    live=F.interpolate(live_img, size=size, mode="bilinear", align_corners=False)[0],
                    reference=F.interpolate(warped, size=size, mode="bilinear", align_corners=False)[0],
                    attention=torch.ones(1, *attention_grid),
                    mask=F.interpolate(mask, size=size, mode="nearest")[0, 0].long(),
                )
            )
    return samples


def collate(samples: list[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.stack([s.live for s in samples]),
        torch.stack([s.reference for s in samples]),
        torch.stack([s.attention for s in samples]),
        torch.stack([s.mask for s in samples]),
    )
