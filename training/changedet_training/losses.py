"""The change detector's loss: cross-entropy with a weight on the change class, plus soft Dice.

CSCDNet trains with plain 2-class cross-entropy. On the simulator's frames the changed pixels are a few
per cent of a frame (``train_detector`` logs the fraction of its training set), and with a from-scratch
encoder and a CPU budget of a few hundred steps plain cross-entropy settles on "no change" everywhere:
the first pipeline-trained detectors (450 steps, unweighted) reached a validation F1 of 0.004–0.013.
Weighting the change class by the background/change pixel ratio makes both classes count equally per
step, and a soft Dice term on the change probability rewards overlap, the quantity pixel F1 measures.
``--change-weight 1 --dice 0`` is CSCDNet's loss.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def change_fraction(masks: list[torch.Tensor]) -> float:
    """Fraction of changed pixels over ``masks`` ([H,W], 1 = changed)."""
    changed = sum(int(m.sum()) for m in masks)
    total = sum(m.numel() for m in masks)
    return changed / max(total, 1)


def balanced_change_weight(fraction: float, cap: float) -> float:
    """The background/change ratio ``(1 − f) / f``, at most ``cap`` (and 1 when nothing changed)."""
    if fraction <= 0.0:
        return 1.0
    return min((1.0 - fraction) / fraction, cap)


def change_loss(logits: torch.Tensor, mask: torch.Tensor, change_weight: float, dice: float) -> torch.Tensor:
    """``logits`` [N,2,H,W], ``mask`` [N,H,W] (1 = changed): weighted cross-entropy + ``dice`` · soft Dice."""
    weight = torch.tensor([1.0, change_weight], dtype=logits.dtype, device=logits.device)
    loss = F.cross_entropy(logits, mask, weight=weight)
    if dice > 0.0:
        prob = torch.softmax(logits, dim=1)[:, 1]
        truth = mask.to(prob.dtype)
        overlap = (prob * truth).sum()
        loss = loss + dice * (1.0 - (2.0 * overlap + 1.0) / (prob.sum() + truth.sum() + 1.0))
    return loss
