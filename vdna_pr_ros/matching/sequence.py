"""
Causal sequence matching over the last D query windows, on shortlists (SeqSLAM-like).

For query window ``t`` each recent query window ``t - s`` (``s < D``) has a shortlist: its
``K`` nearest map entries and their distances, from the search that ran when it arrived. A
distance is made relative to its own query (divided by the query's largest shortlist distance),
so every window weighs the same whatever its contrast, and an entry outside a shortlist counts
as 1 ("no closer than the K-th neighbour"). A candidate entry ``c`` of the current shortlist at
speed ratio ``v`` (map entries advanced per query window) is scored by the mean relative
distance along the straight path ``round(c - v * s)``, ``s = 0 .. D - 1``, through the recent
shortlists; its sequence score is the best over the speeds (lower is better, in [0, 1]).

Two refinements keep the first places of a trajectory and short revisits matchable:

* **Boundaries.** A path step that falls outside the searchable entries (before the map's
  first entry, past its newest, into the recent part an online map excludes) carries no
  evidence: the path is scored on its steps inside, and only when at least ``min_steps`` of
  them are (else it scores 1). Counting outside steps as non-matches would make the map's
  first places, where a robot coming home closes its loop, unable to win a sequence.
* **Adaptive depth.** A revisit that began a few windows ago shares only those windows with
  the map; the older ones show the way there. With ``min_depth`` < D the score is the best
  mean over the path's recent sub-sequences ``s = 0 .. d - 1``, ``min_depth <= d <= D``, so a
  loop closes after ``min_depth`` windows of overlap rather than after D. Every candidate is
  scored the same way, so the ratio test still compares like with like.

Only ``K x speeds x D`` look-ups per query: the cost does not grow with the map. Speeds below 1
match a robot slower than the map's keyframing (a map built from every N-th window is speed
1 / N). A window reset (a gap, stamps going backwards) restarts the sequence; with D = 1 the
ranking is the plain single-window search.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from vdna_pr_ros.errors import ConfigError


def speed_ratios(speed_min: float, speed_max: float, steps: int) -> np.ndarray:
    """Return ``steps`` speed ratios from ``speed_min`` to ``speed_max`` (geometric)."""
    if not 0 < speed_min <= speed_max or steps < 1:
        raise ConfigError(f'speed range [{speed_min}, {speed_max}] x {steps}: need 0 < '
                          'speed_min <= speed_max and speed_steps >= 1')
    if steps == 1 or speed_min == speed_max:
        return np.array([np.sqrt(speed_min * speed_max)])
    return np.geomspace(speed_min, speed_max, steps)


@dataclass
class SequenceResult:
    """Candidates of one query window, best sequence score first."""

    #: (C,) map entries.
    entries: np.ndarray
    #: (C,) sequence score in [0, 1] (mean relative distance along the best path).
    scores: np.ndarray
    #: (C,) this window's own L2 distance to the entry.
    distances: np.ndarray
    #: (C,) speed ratio of the best path.
    speeds: np.ndarray
    #: Query windows the scores aggregate (D, or fewer just after a reset).
    depth: int


class _Shortlist:
    """One query window's shortlist, sorted by entry for look-ups."""

    __slots__ = ('entries', 'relative', 'best')

    def __init__(self, entries: np.ndarray, distances: np.ndarray, spread: int) -> None:
        keep = entries >= 0
        entries, distances = entries[keep], distances[keep]
        scale = float(distances.max()) if distances.size else 1.0
        # the nearest few, which later windows project forward as candidates
        self.best = entries[np.argsort(distances, kind='stable')[:spread]]
        order = np.argsort(entries, kind='stable')
        self.entries = entries[order]
        self.relative = distances[order] / scale if scale > 0 else np.zeros(len(order))

    def lookup(self, wanted: np.ndarray) -> np.ndarray:
        """Relative distances of ``wanted`` entries (1 where not in the shortlist)."""
        if not self.entries.size:
            return np.ones(wanted.shape)
        pos = np.minimum(np.searchsorted(self.entries, wanted), self.entries.size - 1)
        return np.where(self.entries[pos] == wanted, self.relative[pos], 1.0)


class SequenceMatcher:
    """Stateful, causal scorer: feed each query window's shortlist in stream order."""

    def __init__(self, length: int = 1, speeds: np.ndarray | None = None,
                 spread: int = 5, min_steps: int = 1, min_depth: int = 0) -> None:
        """
        Aggregate ``length`` (D) windows at each of ``speeds`` (default: 1 only).

        ``min_steps``: fewest path steps inside the searchable entries for a path to score;
        ``min_depth``: shortest recent sub-sequence scored (0 or >= D: the full depth only).
        """
        if length < 1 or spread < 0 or min_steps < 1 or min_depth < 0:
            raise ConfigError(f'sequence_length and min_steps must be >= 1, spread and '
                              f'min_depth >= 0, got {length}, {min_steps}, {spread} and '
                              f'{min_depth}')
        self.length, self.spread = int(length), int(spread)
        self.min_steps = int(min_steps)
        self.min_depth = int(min_depth) if 0 < min_depth < length else int(length)
        self.speeds = np.asarray([1.0] if speeds is None else speeds, np.float64)
        self._steps = np.arange(self.length)
        self._history: deque[_Shortlist] = deque(maxlen=self.length)

    def reset(self) -> None:
        """Start a new sequence (the next window has no past)."""
        self._history.clear()

    def candidates(self, limit: int) -> np.ndarray:
        """Return the current shortlist plus the recent windows' nearest entries, carried on."""
        parts = [self._history[0].entries]
        for s, past in enumerate(self._history):
            if s and past.best.size:
                moved = past.best[:, None] + self.speeds[None, :] * s
                parts.append(np.rint(moved).astype(np.int64).ravel())
        cand = np.unique(np.concatenate(parts))
        return cand[(cand >= 0) & (cand < limit)]

    def step(self, entries: np.ndarray, distances: np.ndarray,
             limit: int | None = None) -> SequenceResult:
        """
        Score the current window's shortlist ``entries`` (K,) / ``distances`` (K,).

        Candidates are the shortlist and, carried forward along every speed, the ``spread``
        nearest entries of each recent window (an entry the current window missed can still
        win on its sequence); ``limit`` bounds them to the searchable entries. A candidate
        outside the current shortlist has distance NaN (not measured for this window).
        """
        entries = np.asarray(entries, np.int64).reshape(-1)
        distances = np.asarray(distances, np.float64).reshape(-1)
        current = _Shortlist(entries, distances, self.spread)
        self._history.appendleft(current)
        depth = len(self._history)
        if not current.entries.size:
            empty = np.zeros(0)
            return SequenceResult(np.zeros(0, np.int64), empty, empty, empty, depth)
        top = int(current.entries.max()) + 1 if limit is None else int(limit)
        cand = self.candidates(max(top, int(current.entries.max()) + 1))
        pos = np.searchsorted(current.entries, cand)
        pos = np.minimum(pos, current.entries.size - 1)
        inside = current.entries[pos] == cand
        scale = float(distances[entries >= 0].max())
        own = np.where(inside, current.relative[pos] * scale, np.nan)
        steps = self._steps[:depth]
        # (C, V, S) entries along each candidate's path back in time
        path = np.rint(cand[:, None, None]
                       - self.speeds[None, :, None] * steps[None, None, :]).astype(np.int64)
        rel = np.empty(path.shape)
        for s, past in enumerate(self._history):
            rel[:, :, s] = past.lookup(path[:, :, s])
        inside = (path >= 0) & (path < top)
        full, recent = self.path_scores(rel, inside)
        # the speed from the whole path (short sub-sequences barely tell speeds apart)
        best = full.argmin(axis=1)
        scores = recent[np.arange(cand.size), best]
        order = np.lexsort((np.nan_to_num(own, nan=np.inf), scores))
        return SequenceResult(cand[order], scores[order], own[order],
                              self.speeds[best][order], depth)

    def path_scores(self, rel: np.ndarray, inside: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Score paths from their steps' relative distances ``rel`` (..., S), newest step first.

        Only steps ``inside`` the searchable entries count, and a sub-sequence scores only
        with at least ``min_steps`` of them (1 where it has fewer). Return the whole path's
        score and the best over its recent sub-sequences of ``min_depth`` .. S steps.
        """
        total = np.cumsum(np.where(inside, rel, 0.0), axis=-1)
        count = np.cumsum(inside, axis=-1)
        depth = rel.shape[-1]
        first = min(self.min_depth, depth) - 1
        total, count = total[..., first:], count[..., first:]
        # just after a reset the whole history may be shorter than min_steps
        need = min(self.min_steps, depth)
        mean = np.where(count >= need, total / np.maximum(count, 1), 1.0)
        return mean[..., -1], mean.min(axis=-1)
