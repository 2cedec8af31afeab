"""Per-feature dataset statistics that merge exactly without re-reading frames.

For each feature, element-wise over its flattened per-frame values: count, float64 sum and sum of
squares, min, max, and a histogram over fixed, uniform bin edges (from the feature's
``hist_range``, stored in the manifest) with separate under/overflow counts. Two datasets'
statistics add, so appending or merging datasets never rescans them; quantiles come from the
histogram (never averaged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mocapkit.clip import FeatureSpec
from mocapkit.normalization import VAE_FEATURE_STD_FLOOR, floored_std

HIST_BINS = 64
"""Lower bound of standard deviations used to normalize, so constant dimensions stay finite."""


@dataclass
class FeatureStats:
    """Mergeable statistics of one feature, (D,) per element (D = values per frame)."""

    count: int
    sum: np.ndarray  # (D,) float64
    sum_sq: np.ndarray  # (D,) float64
    min: np.ndarray  # (D,)
    max: np.ndarray  # (D,)
    hist_edges: np.ndarray  # (B + 1,)
    hist: np.ndarray  # (D, B) int64
    underflow: np.ndarray  # (D,) int64, values below hist_edges[0]
    overflow: np.ndarray  # (D,) int64, values above hist_edges[-1]

    @staticmethod
    def empty(spec: FeatureSpec, bins: int = HIST_BINS) -> "FeatureStats":
        size = spec.size
        return FeatureStats(
            count=0, sum=np.zeros(size), sum_sq=np.zeros(size),
            min=np.full(size, np.inf), max=np.full(size, -np.inf),
            hist_edges=np.linspace(spec.hist_range[0], spec.hist_range[1], bins + 1),
            hist=np.zeros((size, bins), np.int64), underflow=np.zeros(size, np.int64),
            overflow=np.zeros(size, np.int64),
        )

    @staticmethod
    def of(values: np.ndarray, spec: FeatureSpec) -> "FeatureStats":
        """Statistics of (N, *spec.shape) values (NaN-free)."""
        stats = FeatureStats.empty(spec)
        stats.add(values)
        return stats

    def add(self, values: np.ndarray) -> None:
        """Accumulate (N, ...) values in place."""
        flat = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
        if not len(flat):
            return
        self.count += len(flat)
        self.sum += flat.sum(0)
        self.sum_sq += np.square(flat).sum(0)
        self.min = np.minimum(self.min, flat.min(0))
        self.max = np.maximum(self.max, flat.max(0))
        edges = self.hist_edges
        bins = len(edges) - 1
        self.underflow += (flat < edges[0]).sum(0)
        self.overflow += (flat > edges[-1]).sum(0)
        inside = (flat >= edges[0]) & (flat <= edges[-1])
        # uniform edges: the bin by arithmetic (searchsorted is ~10x slower); the last bin
        # includes the right edge
        scale = bins / (edges[-1] - edges[0])
        which = np.clip(((flat - edges[0]) * scale).astype(np.int64), 0, bins - 1)
        element = np.broadcast_to(np.arange(flat.shape[1]), flat.shape)
        keys = (element * bins + which)[inside]
        self.hist += np.bincount(keys, minlength=self.hist.size).reshape(self.hist.shape)

    def merge(self, other: "FeatureStats") -> "FeatureStats":
        """Statistics of the union of two datasets (edges must be equal)."""
        if not np.array_equal(self.hist_edges, other.hist_edges):
            raise ValueError("cannot merge statistics with different histogram edges")
        return FeatureStats(
            count=self.count + other.count, sum=self.sum + other.sum,
            sum_sq=self.sum_sq + other.sum_sq, min=np.minimum(self.min, other.min),
            max=np.maximum(self.max, other.max), hist_edges=self.hist_edges.copy(),
            hist=self.hist + other.hist, underflow=self.underflow + other.underflow,
            overflow=self.overflow + other.overflow,
        )

    @property
    def mean(self) -> np.ndarray:
        return self.sum / max(self.count, 1)

    @property
    def std(self) -> np.ndarray:
        """Population standard deviation per element."""
        var = self.sum_sq / max(self.count, 1) - np.square(self.mean)
        return np.sqrt(np.maximum(var, 0.0))

    def normalization(self, floor: float = VAE_FEATURE_STD_FLOOR) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(mean, std)`` per element for ``(x - mean) / std``, std floored
        (`mocapkit.normalization`)."""
        return self.mean.astype(np.float32), floored_std(self.std, floor).astype(np.float32)

    def quantile(self, q: float) -> np.ndarray:
        """(D,) approximate q-quantile from the histogram (linear within a bin; under/overflow
        mass placed at min/max)."""
        edges = self.hist_edges
        counts = np.concatenate([self.underflow[:, None], self.hist, self.overflow[:, None]], 1)
        cum = np.cumsum(counts, 1)
        target = q * cum[:, -1]
        out = np.empty(len(counts))
        lows = np.concatenate([[-np.inf], edges[:-1], [np.inf]])
        highs = np.concatenate([[-np.inf], edges[1:], [np.inf]])
        for d in range(len(counts)):  # D is small (per feature element), not a hot path
            b = int(np.searchsorted(cum[d], target[d], side="left"))
            if b == 0:
                out[d] = self.min[d]
            elif b == counts.shape[1] - 1:
                out[d] = self.max[d]
            else:
                before = cum[d, b - 1]
                frac = (target[d] - before) / max(counts[d, b], 1)
                out[d] = lows[b] + frac * (highs[b] - lows[b])
        return np.clip(out, self.min, self.max)

    def to_json(self) -> dict:
        finite = self.count > 0
        return {
            "count": int(self.count),
            "sum": self.sum.tolist(), "sum_sq": self.sum_sq.tolist(),
            "min": self.min.tolist() if finite else None,
            "max": self.max.tolist() if finite else None,
            "hist_edges": self.hist_edges.tolist(), "hist": self.hist.tolist(),
            "underflow": self.underflow.tolist(), "overflow": self.overflow.tolist(),
        }

    @staticmethod
    def from_json(obj: dict) -> "FeatureStats":
        size = len(obj["sum"])
        return FeatureStats(
            count=int(obj["count"]), sum=np.asarray(obj["sum"], np.float64),
            sum_sq=np.asarray(obj["sum_sq"], np.float64),
            min=np.asarray(obj["min"] if obj["min"] is not None else [np.inf] * size),
            max=np.asarray(obj["max"] if obj["max"] is not None else [-np.inf] * size),
            hist_edges=np.asarray(obj["hist_edges"], np.float64),
            hist=np.asarray(obj["hist"], np.int64).reshape(size, -1),
            underflow=np.asarray(obj["underflow"], np.int64),
            overflow=np.asarray(obj["overflow"], np.int64),
        )
