"""A Gaussian kernel density estimate with exact log densities, far from the data too.

The estimator is scikit-learn's ``KernelDensity(kernel="gaussian")``, which MAAD used, without
its tree bounds: those misestimate the log density of points far from the data (scikit-learn
issues #7492 and #27186; measured up to 59 nats off on STGAE codes), which is exactly where an
anomaly score lives. Here each query's log density is a log-sum-exp over the training points,
relative to its largest term, so nothing underflows however far the query lies.

To stay fast with ~10^5 training points, terms that cannot matter are skipped: points and
queries are split into boxes of a few dozen nearby rows (a median split along the widest axis),
and a box of points is left out for a box of queries when even its nearest corner lies so far
that each of its kernel terms is below ``exp(-CUTOFF)`` times the query's largest term (the one
of its nearest training point, found exactly with a KD tree). With ``CUTOFF = 50`` the terms
left out sum to less than ``M exp(-50) < 2e-16`` relative for M < 10^6 training points: the
result equals the full sum within float64 rounding.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from sklearn.neighbors import KDTree


def leaves(points: np.ndarray, size: int) -> list[np.ndarray]:
    """Row indices of ``points`` (M, d) split into groups of at most ``size`` nearby rows
    (recursive median split along the widest axis; deterministic)."""
    out, stack = [], [np.arange(len(points))]
    while stack:
        idx = stack.pop()
        if len(idx) <= size:
            out.append(idx)
            continue
        sub = points[idx]
        axis = int(np.argmax(sub.max(0) - sub.min(0)))
        half = len(idx) // 2
        part = np.argpartition(sub[:, axis], half)
        stack += [idx[part[half:]], idx[part[:half]]]
    return out


class GaussianKDE:
    """Gaussian kernel density estimate with exact log densities (see the module docstring).

    Identical training points are held once with their count as weight, and identical
    queries are evaluated once; neither changes a density.
    """

    POINT_LEAF = 32  #: training points per box
    QUERY_LEAF = 64  #: queries per box
    CUTOFF = 50.0  #: [nats] kernel terms below exp(-CUTOFF) times a query's largest term may be left out
    PAIRS_PER_CHUNK = 1 << 22  #: query x training-point pairs per distance matrix (float64: 32 MiB)

    def __init__(self, bandwidth: float) -> None:
        if bandwidth <= 0:
            raise ValueError(f"bandwidth must be > 0, got {bandwidth}")
        self.bandwidth = bandwidth
        self.points_: torch.Tensor | None = None  #: (M', d) float64 distinct training points, box by box
        self.log_weights_: torch.Tensor | None = None  #: (M',) log counts
        self.log_norm_: float = 0.0
        self._box_lo: np.ndarray | None = None  #: (L, d) lower corner of each box of points
        self._box_hi: np.ndarray | None = None  #: (L, d) upper corner
        self._box_sizes: np.ndarray | None = None  #: (L,) points per box, in the order of ``points_``
        self._tree: KDTree | None = None

    def fit(self, points: np.ndarray) -> GaussianKDE:
        """Fit on ``points`` (M, d)."""
        unique, counts = np.unique(np.asarray(points, np.float64), axis=0, return_counts=True)
        boxes = leaves(unique, self.POINT_LEAF)
        order = np.concatenate(boxes)
        unique, counts = unique[order], counts[order]
        self.points_ = torch.from_numpy(unique)
        self.log_weights_ = torch.from_numpy(np.log(counts.astype(np.float64)))
        self._box_sizes = np.array([len(b) for b in boxes])
        starts = np.concatenate([[0], np.cumsum(self._box_sizes)[:-1]])
        self._box_lo = np.minimum.reduceat(unique, starts, axis=0)
        self._box_hi = np.maximum.reduceat(unique, starts, axis=0)
        self._tree = KDTree(unique)
        d = unique.shape[1]
        self.log_norm_ = math.log(counts.sum()) + d / 2 * math.log(2 * math.pi * self.bandwidth**2)
        return self

    def score_samples(self, queries: np.ndarray) -> np.ndarray:
        """Log density at each row of ``queries`` (Q, d) -> (Q,)."""
        if self.points_ is None:
            raise RuntimeError("GaussianKDE: call fit() first")
        unique, inverse = np.unique(np.asarray(queries, np.float64), axis=0, return_inverse=True)
        nearest = self._tree.query(unique, k=1)[0][:, 0]
        reach = 2.0 * self.bandwidth**2 * self.CUTOFF  # [latent units^2] beyond the nearest point
        log_density = np.empty(len(unique))
        for rows in leaves(unique, self.QUERY_LEAF):
            q = unique[rows]
            gap = np.maximum(0.0, np.maximum(self._box_lo - q.max(0), q.min(0) - self._box_hi))
            near = (gap**2).sum(1) <= nearest[rows].max() ** 2 + reach
            keep = torch.from_numpy(np.repeat(near, self._box_sizes))
            log_density[rows] = self._log_sum(torch.from_numpy(q), self.points_[keep], self.log_weights_[keep])
        return (log_density - self.log_norm_)[inverse.reshape(-1)]

    def _log_sum(self, q: torch.Tensor, points: torch.Tensor, log_weights: torch.Tensor) -> np.ndarray:
        """``log sum_p w_p exp(-||q - p||^2 / 2h^2)`` per row of ``q`` over ``points``."""
        scale = -0.5 / self.bandwidth**2
        p2 = (points**2).sum(1)
        out = []
        for chunk in q.split(max(1, self.PAIRS_PER_CHUNK // len(points))):
            d2 = torch.addmm(p2 + (chunk**2).sum(1, keepdim=True), chunk, points.T, alpha=-2.0).clamp_min_(0.0)
            out.append(torch.logsumexp(d2.mul_(scale).add_(log_weights), dim=1))
        return torch.cat(out).numpy()
