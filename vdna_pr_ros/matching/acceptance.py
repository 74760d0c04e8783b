"""
Which best matches to trust: score threshold, ratio test and k-of-m agreement.

A loop closure that is wrong corrupts a SLAM graph, so the best candidate of a query window is
*accepted* only when all of these hold:

* its sequence score is at most ``accept_score``;
* ratio test: ``ratio = best score / best score outside the best's neighbourhood`` (entries
  more than ``neighbourhood`` away; 1 when there is none) is at most ``accept_ratio``. The
  ratio is scale-free (a domain that makes every distance larger moves both scores), which
  is why a threshold calibrated on one pair of traverses can hold on another;
* agreement: at least ``agree_k`` of the last ``agree_m`` detections (this one included)
  lie on a path the current best continues: an earlier best ``j`` windows back at entry
  ``e`` agrees when the current best is within ``[e + speed_min * j, e + speed_max * j]``,
  widened by ``neighbourhood``.

A ratio test needs competitors: while fewer than ``2 * neighbourhood + 2`` entries are
searchable (an online map's first minutes, most of it still in its excluded recent part) no
entry can lie outside the best's neighbourhood on both sides, so nothing is accepted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.matching.sequence import SequenceResult


@dataclass(frozen=True)
class Decision:
    """Acceptance of one query window's best candidate."""

    accepted: bool
    #: Best sequence score (1 when there is no candidate).
    score: float
    #: Best score / best score outside the neighbourhood (1 when none).
    ratio: float
    #: How many of the last m detections agree with this one.
    consistency: int


def ratio_test(result: SequenceResult, neighbourhood: int) -> float:
    """Return best score / best score among candidates farther than ``neighbourhood``."""
    if not result.entries.size:
        return 1.0
    best, score = result.entries[0], float(result.scores[0])
    outside = np.abs(result.entries - best) > neighbourhood
    other = float(result.scores[outside].min()) if outside.any() else 1.0
    if other <= 0:
        return 1.0
    return min(score / other, 1.0)


class Acceptor:
    """Stateful acceptance in stream order (the agreement looks at recent detections)."""

    def __init__(self, accept_score: float = 1.0, accept_ratio: float = 1.0,
                 neighbourhood: int = 10, agree_k: int = 1, agree_m: int = 1,
                 speed_min: float = 1.0, speed_max: float = 1.0) -> None:
        """Thresholds as in the module docstring."""
        if not 1 <= agree_k <= agree_m:
            raise ConfigError(f'k-of-m agreement needs 1 <= agree_k <= agree_m, got '
                              f'{agree_k} of {agree_m}')
        if neighbourhood < 0:
            raise ConfigError(f'neighbourhood must be >= 0, got {neighbourhood}')
        self.accept_score, self.accept_ratio = float(accept_score), float(accept_ratio)
        self.neighbourhood = int(neighbourhood)
        self.agree_k, self.agree_m = int(agree_k), int(agree_m)
        self.speed_min, self.speed_max = float(speed_min), float(speed_max)
        # the m - 1 previous detections: with the current one, the last m
        self._recent: deque[tuple[int, int]] = deque(maxlen=self.agree_m - 1)
        self._t = 0

    def reset(self) -> None:
        """Forget earlier detections (a new sequence)."""
        self._recent.clear()

    def agreement(self, entry: int) -> int:
        """Count the recent detections (and this one) that ``entry`` continues."""
        if not self._recent:
            return 1
        t = np.array([r[0] for r in self._recent])
        past = np.array([r[1] for r in self._recent])
        lag = self._t - t
        lo = past + self.speed_min * lag - self.neighbourhood
        hi = past + self.speed_max * lag + self.neighbourhood
        return 1 + int(np.count_nonzero((entry >= lo) & (entry <= hi)))

    def min_searchable(self) -> int:
        """Return the fewest searchable entries a meaningful ratio test needs."""
        return 2 * self.neighbourhood + 2

    def step(self, result: SequenceResult, searchable: int | None = None) -> Decision:
        """Decide on the best candidate of ``result`` (best first) among ``searchable``."""
        self._t += 1
        if not result.entries.size:
            return Decision(False, 1.0, 1.0, 0)
        entry, score = int(result.entries[0]), float(result.scores[0])
        ratio = ratio_test(result, self.neighbourhood)
        consistency = self.agreement(entry)
        self._recent.appendleft((self._t, entry))
        accepted = (score <= self.accept_score and ratio <= self.accept_ratio
                    and consistency >= self.agree_k
                    and (searchable is None or searchable >= self.min_searchable()))
        return Decision(bool(accepted), score, ratio, consistency)
