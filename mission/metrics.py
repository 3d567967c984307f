"""Navigation metrics as the TravelUAV benchmark computes them (SR, OSR, SPL, NE, Easy/Hard split).

Per episode, with r = ``success_radius_m`` (20 m in TravelUAV):

* SR: the agent predicted stop AND its final position is within r of the target.
* OSR: a success, or some point of the trajectory came within r of the target.
* SPL (successes only, else 0): L = max(GT path length - r, 0); SPL = L / max(L, flown path length),
  0 when L = 0. Averaged over ALL episodes, so failures count as 0.
* NE: distance from the final position to the END of the ground-truth trajectory.
* Easy: GT path length <= 250 m; Hard: longer.

Distances are 3-D, as TravelUAV works on 3-D positions: a vehicle hovering 30 m straight above
the target has not succeeded. Positions are any consistent Cartesian frame (e.g. NED metres).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

Vec3 = tuple[float, float, float]

SUCCESS_RADIUS_M = 20.0
EASY_MAX_GT_PATH_M = 250.0


@dataclass(frozen=True)
class EpisodeResult:
    stopped: bool  # the agent predicted stop (not: ran out of steps / was aborted)
    final_position: Vec3
    trajectory: Sequence[Vec3]  # flown positions in order; final_position is appended if missing
    target_position: Vec3
    gt_path_length_m: float
    gt_end_position: Vec3
    landing_error_m: float | None = None  # horizontal miss at touchdown, when it landed


@dataclass(frozen=True)
class EpisodeMetrics:
    success: bool
    oracle_success: bool
    spl: float  # 0..1
    ne_m: float
    path_length_m: float
    hard: bool


def distance(a: Sequence[float], b: Sequence[float]) -> float:
    return math.dist(a, b)


def path_length(points: Sequence[Sequence[float]]) -> float:
    """Length of the polyline through ``points`` (0 for fewer than two)."""
    return sum(math.dist(p, q) for p, q in zip(points[:-1], points[1:], strict=True))


def _flown(result: EpisodeResult) -> list[tuple[float, ...]]:
    pts = [tuple(map(float, p)) for p in result.trajectory]
    final = tuple(map(float, result.final_position))
    if not pts or pts[-1] != final:
        pts.append(final)
    return pts


def episode_success(stopped: bool, final_position: Sequence[float], target_position: Sequence[float],
                    success_radius_m: float = SUCCESS_RADIUS_M) -> bool:
    """SR's test for one episode: it predicted stop within the success radius (3-D) of the target."""
    return stopped and distance(final_position, target_position) <= success_radius_m


def evaluate_episode(
    result: EpisodeResult,
    success_radius_m: float = SUCCESS_RADIUS_M,
    easy_max_gt_path_m: float = EASY_MAX_GT_PATH_M,
) -> EpisodeMetrics:
    flown = _flown(result)
    success = episode_success(result.stopped, result.final_position, result.target_position, success_radius_m)
    oracle = success or any(distance(p, result.target_position) <= success_radius_m for p in flown)
    flown_len = path_length(flown)
    gt_len = max(result.gt_path_length_m - success_radius_m, 0.0)
    spl = gt_len / max(gt_len, flown_len) if success and gt_len > 0.0 else 0.0
    return EpisodeMetrics(
        success=success,
        oracle_success=oracle,
        spl=spl,
        ne_m=distance(result.final_position, result.gt_end_position),
        path_length_m=flown_len,
        hard=result.gt_path_length_m > easy_max_gt_path_m,
    )


def _row(episodes: list[tuple[EpisodeResult, EpisodeMetrics]]) -> dict[str, float | int | None]:
    n = len(episodes)
    if n == 0:
        return {"n": 0, "sr": None, "osr": None, "spl": None, "ne": None, "landing_error": None}
    landing = [r.landing_error_m for r, _ in episodes if r.landing_error_m is not None]
    return {
        "n": n,
        "sr": 100.0 * sum(m.success for _, m in episodes) / n,
        "osr": 100.0 * sum(m.oracle_success for _, m in episodes) / n,
        "spl": 100.0 * sum(m.spl for _, m in episodes) / n,
        "ne": sum(m.ne_m for _, m in episodes) / n,
        "landing_error": sum(landing) / len(landing) if landing else None,
    }


def aggregate(
    results: Iterable[EpisodeResult],
    success_radius_m: float = SUCCESS_RADIUS_M,
    easy_max_gt_path_m: float = EASY_MAX_GT_PATH_M,
) -> dict[str, dict[str, float | int | None]]:
    """Rows "full", "easy", "hard", each {n, sr %, osr %, spl %, ne m, landing_error m}.

    Empty rows have n = 0 and None elsewhere; landing_error averages only the episodes that have one.
    """
    scored = [(r, evaluate_episode(r, success_radius_m, easy_max_gt_path_m)) for r in results]
    return {
        "full": _row(scored),
        "easy": _row([x for x in scored if not x[1].hard]),
        "hard": _row([x for x in scored if x[1].hard]),
    }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a success rate (fractions; z = 1.96: 95 %). It stays inside [0, 1] and
    is not degenerate at 0 or n successes, which the normal approximation is on a 48-episode slice."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n > 0, got {successes} of {n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class PairedComparison:
    """Two policies' successes on the same episodes: where they agree, where each alone succeeds, and
    the exact two-sided sign test (McNemar's exact test) on the episodes where they disagree."""

    both: int
    only_a: int
    only_b: int
    neither: int
    p_value: float  # chance of a split at least this uneven among the disagreements if A and B were equal


def paired_comparison(a: Sequence[bool], b: Sequence[bool]) -> PairedComparison:
    """Compare success flags of two policies episode by episode (a[i] and b[i]: the same episode)."""
    if len(a) != len(b):
        raise ValueError(f"paired comparison needs the same episodes, got {len(a)} and {len(b)}")
    both = sum(x and y for x, y in zip(a, b, strict=True))
    only_a = sum(x and not y for x, y in zip(a, b, strict=True))
    only_b = sum(y and not x for x, y in zip(a, b, strict=True))
    n = only_a + only_b
    # Under equal policies each disagreement falls either way with probability 1/2.
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2 ** n  # int / int: exact for any n
    return PairedComparison(both, only_a, only_b, len(a) - both - only_a - only_b, min(1.0, 2.0 * tail))


__all__ = [
    "EASY_MAX_GT_PATH_M",
    "SUCCESS_RADIUS_M",
    "EpisodeMetrics",
    "EpisodeResult",
    "PairedComparison",
    "aggregate",
    "distance",
    "episode_success",
    "evaluate_episode",
    "paired_comparison",
    "path_length",
    "wilson_interval",
]
