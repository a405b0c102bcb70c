"""Bootstrap confidence intervals shared by ``scripts/evaluate.py`` and ``scripts/plot.py``.

    from stats import bootstrap_ci
    mean, lo, hi = bootstrap_ci([812.0, 790.5, 801.2])            # 95 % CI of the mean
    mean, lo, hi = bootstrap_ci(curves, axis=0)                    # curves (n_seeds, T) -> (T,) each

Percentile bootstrap of the mean: resample the n values with replacement ``n_boot`` times,
take the mean of each resample, and report the ``(1 - confidence) / 2`` and
``(1 + confidence) / 2`` quantiles of those means. The resampling is seeded, so the same
input always gives the same interval. With one value the interval is that value.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bootstrap_ci"]


def bootstrap_ci(values, confidence: float = 0.95, n_boot: int = 10_000, seed: int = 0, axis: int | None = None):
    """Mean and percentile-bootstrap CI of the mean.

    Args:
        values: 1-D sequence of samples (``axis=None``), or an array whose ``axis`` indexes
            the samples (e.g. seeds x steps with ``axis=0``); the same resamples are used for
            every other index, so a curve's band is consistent along the curve.
        confidence: coverage of the interval, in (0, 1).
        n_boot: number of bootstrap resamples.
        seed: seed of the resampling.

    Returns:
        ``(mean, low, high)``: floats for 1-D input, arrays (the other axes) otherwise.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if int(n_boot) < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    x = np.asarray(values, dtype=np.float64)
    if axis is None:
        x = x.reshape(-1)
        axis = 0
    x = np.moveaxis(x, axis, 0)
    n = x.shape[0]
    if n == 0:
        raise ValueError("bootstrap_ci needs at least one value")
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap_ci got a NaN or infinite value")
    flat = x.reshape(n, -1)
    mean = flat.mean(axis=0)
    if n == 1:
        lo = hi = mean
    else:
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, n, size=(int(n_boot), n))
        # weights[b, i] = how often sample i is in resample b, / n  ->  resampled means = weights @ x
        weights = np.zeros((int(n_boot), n))
        np.add.at(weights, (np.arange(int(n_boot))[:, None], idx), 1.0 / n)
        means = weights @ flat
        alpha = (1.0 - confidence) / 2.0
        lo, hi = np.quantile(means, [alpha, 1.0 - alpha], axis=0)
    shape = x.shape[1:]
    if shape == ():
        return float(mean[0]), float(np.asarray(lo).reshape(-1)[0]), float(np.asarray(hi).reshape(-1)[0])
    return mean.reshape(shape), np.asarray(lo).reshape(shape), np.asarray(hi).reshape(shape)
