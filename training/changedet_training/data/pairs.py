"""Frame pairing across runs, the way the service pairs a live frame with a reference (DESIGN §2 step 0).

Training and evaluation pair each live frame with the reference frame nearest to it by *true* pose
(the simulator knows it); the service uses SLAM poses, whose error the warping stage must absorb.
"""

from __future__ import annotations

import math

from .sim import Domain, Frame


def yaw_difference(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def nearest_reference(live: Frame, references: list[Frame], max_yaw_rad: float = math.radians(1.0)) -> Frame:
    """Nearest reference within the yaw gate, else nearest regardless of yaw (paper §III-A)."""

    def dist(f: Frame) -> float:
        return math.hypot(f.pose.x - live.pose.x, f.pose.y - live.pose.y)

    gated = [f for f in references if yaw_difference(f.pose.yaw, live.pose.yaw) < max_yaw_rad]
    return min(gated or references, key=dist)


def live_reference_pairs(domain: Domain) -> list[tuple[Frame, Frame]]:
    """(live, reference) for every live frame of the domain, against all its reference runs."""
    references = [f for r in domain.runs_of("reference") for f in r.frames]
    return [(f, nearest_reference(f, references)) for r in domain.runs_of("live") for f in r.frames]
