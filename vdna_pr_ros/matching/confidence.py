"""
A loop closure's calibrated confidence: the probability that it is correct, from its ratio.

The ratio test's value (best sequence score over the best outside the neighbourhood) is the
evidence that transfers between domains (see :mod:`.acceptance`), so the confidence is a
logistic function of ``log(ratio)`` fitted on a calibration pair's windows (whether each
window's best candidate was right), never on the data it is then used on. A back-end can use
it as the weight of the loop constraint. The fit is a few Newton (IRLS) steps with a small
ridge penalty, so that a calibration pair with no wrong window still gives finite weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vdna_pr_ros.errors import ConfigError

#: Ratios are clipped here before the log (a ratio of 0 means no competitor at all).
_FLOOR = 1e-6


def _features(ratio: np.ndarray) -> np.ndarray:
    return np.log(np.clip(np.asarray(ratio, np.float64), _FLOOR, 1.0))


@dataclass(frozen=True)
class Confidence:
    """``P(correct) = 1 / (1 + exp(-(intercept + slope * log(ratio))))``."""

    intercept: float
    slope: float

    def __call__(self, ratio) -> np.ndarray | float:
        """Return the confidence of each ``ratio`` (NaN ratios give NaN)."""
        z = self.intercept + self.slope * _features(ratio)
        out = 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))
        return float(out) if np.ndim(out) == 0 else out

    def to_dict(self) -> dict:
        """Return what a map's acceptance record stores."""
        return {'model': 'logistic', 'feature': 'log_ratio',
                'intercept': float(self.intercept), 'slope': float(self.slope)}

    @classmethod
    def from_dict(cls, record: dict) -> 'Confidence':
        """Read :meth:`to_dict`'s record; a ConfigError names what is wrong."""
        if record.get('model') != 'logistic' or record.get('feature') != 'log_ratio':
            raise ConfigError(f'confidence model {record!r}: expected a logistic model of '
                              'log_ratio (this version knows no other)')
        return cls(float(record['intercept']), float(record['slope']))


def fit_confidence(ratio, correct, ridge: float = 1e-2, steps: int = 50) -> Confidence:
    """
    Fit :class:`Confidence` to calibration windows: their ``ratio`` and whether ``correct``.

    Windows whose ratio is not finite (never accepted) are left out. Raises ConfigError when
    fewer than 10 remain.
    """
    ratio = np.asarray(ratio, np.float64)
    correct = np.asarray(correct, bool)
    keep = np.isfinite(ratio) & (ratio <= 1.0)
    if np.count_nonzero(keep) < 10:
        raise ConfigError(f'confidence: {np.count_nonzero(keep)} calibration windows with a '
                          'ratio; need at least 10')
    x = np.stack([np.ones(np.count_nonzero(keep)), _features(ratio[keep])], axis=1)
    y = correct[keep].astype(np.float64)
    w = np.zeros(2)
    for _ in range(steps):
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -50.0, 50.0)))
        grad = x.T @ (p - y) + ridge * w
        hess = (x * (p * (1 - p))[:, None]).T @ x + ridge * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return Confidence(float(w[0]), float(w[1]))
