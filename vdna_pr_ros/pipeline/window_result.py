"""
What processing one full window yields: its candidates and the evidence behind them.

:class:`Result` is what :class:`~vdna_pr_ros.pipeline.live.LivePipeline` returns per window;
the summaries are the matching, acceptance and verification settings and evidence a face
publishes beside the candidates (as the candidates document's blocks of the same names).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from vdna_pr_ros.matching.acceptance import Decision
from vdna_pr_ros.matching.decision import LoopDecision


@dataclass
class Result:
    """One processed full window."""

    stamp_ns: int
    window_stamps: list[int]
    #: Best sequence score first: dicts with entry, stamp_ns, distance (single window; None
    #: when outside its shortlist), sequence_score, speed, origin, pose.
    candidates: list[dict]
    #: Entries the query could match.
    searched: int
    added: bool = False
    timings: dict = field(default_factory=dict)
    #: Acceptance of the best candidate (None when nothing was searchable).
    decision: Decision | None = None
    #: Query windows the sequence scores aggregate.
    depth: int = 0
    #: The decision on the best candidate, with node.accept_distance applied.
    accepted: bool = False
    #: Entry number of the window when it was added online, else None.
    added_entry: int | None = None
    #: Whether the candidates were re-ranked by verification.
    reranked: bool = False
    #: Stamps of the query frames the candidates claim, newest first: the window's and, with
    #: sequence matching, those of the earlier windows of the sequence (verification.window).
    claimed_stamps: list[int] = field(default_factory=list)
    #: The loop-closure decision on the best candidate, after verification (None until the
    #: runner has decided).
    closure: LoopDecision | None = None


class MatchingSummary(NamedTuple):
    """How the window was matched: normalisation and the sequence search's extent."""

    normalisation: str
    sequence_length: int
    depth: int
    speed_min: float
    speed_max: float


class AcceptanceSummary(NamedTuple):
    """The best candidate's acceptance evidence and the thresholds it was held to."""

    sequence_score: float
    ratio: float
    consistency: int
    accept_score: float
    accept_ratio: float
    agree_k: int
    agree_m: int
    accept_distance: float


class VerificationSummary(NamedTuple):
    """How the candidates were verified (the best one's outcome is in its candidate)."""

    enabled: bool
    features: str
    min_inliers: int
    reranked: bool
    intrinsics: bool
