"""Statistics of a sweep's chains: censored epochs to converge, bootstrap intervals, Mann–Whitney U, Wilson intervals.

Pure NumPy/SciPy functions of per-chain arrays (``[E, C]`` or ``[C]``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


def censored_epochs(converged_epoch: np.ndarray, epochs: int) -> np.ndarray:
    """Epochs to converge with chains that never converged censored at ``epochs + 1``."""
    c = np.asarray(converged_epoch)
    return np.where(c >= 0, c, epochs + 1).astype(float)


def first_epoch_at_most(best_energy: np.ndarray, threshold: float) -> np.ndarray:
    """Per chain, the first epoch (from 1) whose best energy is ≤ ``threshold``; -1 if none.

    Args:
      best_energy: ``[E, C]`` best-so-far energy after each epoch.
    """
    hit = np.asarray(best_energy) <= threshold
    return np.where(hit.any(axis=0), hit.argmax(axis=0) + 1, -1)


def median_interval(x: np.ndarray, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the median (fixed seed: the same data give the same interval)."""
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    medians = np.median(x[rng.integers(0, len(x), (n_boot, len(x)))], axis=1)
    lo, hi = np.percentile(medians, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


class Test(NamedTuple):
    """A two-sided Mann–Whitney U test of ``a`` against ``b``, with effect sizes.

    Attributes:
      u: U of ``a`` (pairs with a > b, ties counting ½).
      p: two-sided p-value (asymptotic with tie correction where there are ties); NaN if all values tie.
      less: common-language effect size P(a < b) + ½·P(a = b).
      rank_biserial: 2·less − 1, in [−1, 1]; positive when ``a`` tends to be smaller.
    """

    u: float
    p: float
    less: float
    rank_biserial: float


def mann_whitney(a: np.ndarray, b: np.ndarray) -> Test:
    """Mann–Whitney U of ``a`` vs ``b`` (scipy) and its common-language / rank-biserial effect sizes."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.all(np.concatenate([a, b]) == a[0]):
        u, p = 0.5 * len(a) * len(b), float("nan")
    else:
        res = stats.mannwhitneyu(a, b, alternative="two-sided")
        u, p = float(res.statistic), float(res.pvalue)
    less = 1.0 - u / (len(a) * len(b))
    return Test(u=u, p=p, less=less, rank_biserial=2 * less - 1)


def window(epochs: int) -> int:
    """Epochs that make the 'start' and the 'end' of a run for acceptance rates."""
    return min(10, max(1, epochs // 10))


def pooled_rate(num: np.ndarray, den: np.ndarray) -> float:
    """``sum(num) / sum(den)`` (pooled over epochs and seeds); NaN where ``den`` sums to 0."""
    den = float(np.sum(den))
    return float(np.sum(num)) / den if den > 0 else float("nan")


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a share ``k / n`` (95 % for the default ``z``); (0, 1) for ``n = 0``.

    ``(p + z²/2n ± z·sqrt(p(1−p)/n + z²/4n²)) / (1 + z²/n)``: unlike the normal
    interval it stays inside [0, 1] and is not empty at k = 0 or k = n.
    """
    if n == 0:
        return 0.0, 1.0
    p, z2 = k / n, z * z
    centre, half = p + z2 / (2 * n), z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, (centre - half) / (1 + z2 / n)), min(1.0, (centre + half) / (1 + z2 / n))
