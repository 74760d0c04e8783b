"""
The one loop-closure decision on a query window's best candidate.

Three pieces of evidence, in this order, each able to reject:

* ``sequence``: the matching stage's decision (:class:`~.acceptance.Acceptor`: sequence score,
  ratio test, k-of-m agreement); None when there is no sequence evidence (the fleet store's
  candidates, which are ranked after the map's);
* ``distance``: ``node.accept_distance``, an optional gate on the best candidate's
  single-window distance (off when <= 0). Without sequence evidence it is the only test, so a
  store candidate is accepted only when the gate is on and holds;
* ``verification``: the geometric verification outcome of the best candidate (None when
  verification is off). ``verified`` closes the loop and ``rejected`` (or ``skipped``: no
  time to look) does not. When verification cannot run at all (``not_verifiable``: a frame
  too small or featureless; ``not_available``: the entry stores no features) the decision
  falls back to the sequence evidence held to a stricter ratio threshold, calibrated for
  100 % precision without verification (:class:`ClosureCalibration`, stored in the map).
  Frames too small for local features may go through the cascade's dense stage instead
  (verifier ``dense``): it is too weak to close a loop alone (far places of one traverse
  reach true places' inlier counts: ``bench/results/dense_threshold_nordland.md``), so it
  corroborates the fallback: ``verified`` by it closes when the fallback's ratio test holds
  too, ``rejected`` by it does not close.

A window is *accepted* when the first two hold and a *loop closure* (what a SLAM back-end
should add) when it is accepted and its verification (or the fallback) holds. With
``verify.close_unaccepted`` a verified best candidate closes the loop even when the sequence
test did not accept it (the distance gate, when set, still holds): the sequence thresholds are
calibrated for precision *without* verification, and geometric verification is the stronger
test (RTAB-Map and ORB-SLAM also close on geometric verification of a retrieved hypothesis).
Only local features (``orb``, ``sift``) close this way; the dense stage never does (above).
Every decision
carries a calibrated confidence (:mod:`.confidence`) and names the evidence that decided. The
node (:meth:`~vdna_pr_ros.pipeline.live.LivePipeline.decide_closure`), the offline evaluation
and the scoring of live runs all decide through :func:`decide` or :func:`loop_closure`.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np

from vdna_pr_ros.maps.map_record import calibrated_closure
from vdna_pr_ros.matching.confidence import Confidence

#: Which evidence settled a decision: the test that rejected it, or the last one it passed
#: ('sequence_fallback': verification could not run and the stricter sequence test decided).
EVIDENCE = ('none', 'sequence', 'distance', 'verification', 'sequence_fallback')


#: Verification outcomes that say nothing about the pair (the fallback decides).
UNVERIFIABLE = ('not_verifiable', 'not_available')
#: The cascade's dense stage: it corroborates the fallback, it never closes alone.
DENSE = 'dense'


@dataclass(frozen=True)
class ClosureCalibration:
    """What a map stores for the decision: the fallback threshold and the confidence model."""

    #: Ratio threshold when verification cannot run (100 % precision on the calibration
    #: pair without verification); 0 turns the fallback off.
    fallback_ratio: float
    #: The confidence model (None: confidences are NaN).
    confidence: Confidence | None = None

    @classmethod
    def of_map(cls, db) -> 'ClosureCalibration':
        """Return the calibration stored in map ``db`` (a MapDatabase or None: defaults)."""
        fallback, record = calibrated_closure(db)
        return cls(fallback, Confidence.from_dict(record))


@dataclass(frozen=True)
class LoopDecision:
    """Whether a window's best candidate is accepted and a loop closure, and what decided."""

    accepted: bool
    #: Accepted and, with verification on, verified (or verified by local features alone with
    #: verify.close_unaccepted; for tiny frames the fallback, corroborated by the dense stage).
    loop_closure: bool
    #: One of :data:`EVIDENCE` ('none': there was no candidate).
    decided_by: str
    #: The verifier of the cascade whose outcome counted ('' when none did).
    verifier: str = ''
    #: Calibrated probability that the loop closure is correct, in [0, 1] (NaN: the map
    #: carries no calibration).
    confidence: float = float('nan')


def _accept(sequence: bool | None, distance: float | None, origin: str | None,
            gate: float) -> tuple[bool, str]:
    """Return (accepted, the evidence that settled it) before verification."""
    if origin is None:
        return False, 'none'
    gated = gate > 0
    within = distance is not None and distance <= gate
    if sequence is None:
        # no sequence evidence (store candidates only): the distance gate alone, when set
        return origin == 'store' and gated and within, 'distance'
    if not sequence:
        return False, 'sequence'
    if gated:
        return within, 'distance'
    return True, 'sequence'


def decide(sequence: bool | None, distance: float | None, origin: str | None, gate: float,
           verification: str | None = None, ratio: float = 1.0,
           calibration: ClosureCalibration | None = None, verifier: str = '',
           verified_alone: bool = False) -> LoopDecision:
    """
    Decide on one window's best candidate (evidence as in the module docstring).

    ``distance``: its single-window distance (None: outside the single-window shortlist);
    ``origin``: ``'map'`` or ``'store'``, None when the window has no candidate; ``gate``:
    ``node.accept_distance``; ``verification``: the best candidate's verification status
    (None: verification off); ``ratio``: its ratio test value; ``verifier``: the verifier
    whose outcome that is; ``verified_alone``: ``verify.close_unaccepted`` (a verified
    candidate the sequence test rejected closes the loop).
    """
    accepted, decided_by = _accept(sequence, distance, origin, gate)
    closure, used = accepted, ''
    within_gate = gate <= 0 or (distance is not None and distance <= gate)
    if (not accepted and verified_alone and verification == 'verified'
            and verifier != DENSE and decided_by == 'sequence'):
        if within_gate:
            closure, decided_by, used = True, 'verification', verifier
        else:
            decided_by = 'distance'
    elif accepted and verification is not None:
        fallback = calibration.fallback_ratio if calibration is not None else 0.0
        closes, by_fallback = verification_closes(verification, ratio, fallback, verifier)
        closure = bool(closes)
        if verification in UNVERIFIABLE:
            decided_by, used = 'sequence_fallback', ''
        elif verifier == DENSE and verification == 'verified':
            decided_by, used = 'sequence_fallback', DENSE  # corroborated by the dense stage
        else:
            decided_by, used = 'verification', verifier
    model = calibration.confidence if calibration is not None else None
    confidence = float(model(ratio)) if model is not None and origin is not None else math.nan
    return LoopDecision(bool(accepted), bool(closure), decided_by, used, confidence)


def verification_closes(status, ratio, fallback_ratio: float, verifier=''):
    """
    Return (closes, by fallback): what a verification ``status`` does to an accepted candidate.

    Flags or arrays, for one window or many (``verifier``: the verifier of each status).
    ``verified`` closes; an unverifiable status, or ``verified`` by the dense stage, closes
    when ``ratio`` is within ``fallback_ratio``; anything else does not.
    """
    status = np.asarray(status)
    dense = (status == 'verified') & (np.asarray(verifier) == DENSE)
    by_fallback = (np.isin(status, UNVERIFIABLE) | dense) & (np.asarray(ratio, np.float64)
                                                             <= fallback_ratio)
    return ((status == 'verified') & ~dense) | by_fallback, by_fallback


def loop_closure(accepted, verified, alone=False):
    """
    Return accepted and, when ``verified`` is not None (verification on), verified.

    ``alone``: flags of windows that close whatever the acceptance (verified, with
    ``verify.close_unaccepted``; see :func:`decide`).
    """
    if verified is None:
        return accepted
    if np.ndim(accepted):
        return np.logical_and(accepted, verified) | np.asarray(alone, bool)
    return bool(accepted and verified) or bool(alone)


def accept_best(distances: Sequence[float], gate: float) -> np.ndarray:
    """
    Return the accepted flags of plain rankings' best candidates (no sequence test).

    ``distances``: each query's best distance; not finite when the query has no candidate.
    """
    return np.array([decide(True, float(d), 'map' if np.isfinite(d) else None, gate).accepted
                     for d in np.asarray(distances, np.float64)], bool)
