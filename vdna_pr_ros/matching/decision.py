"""
The one loop-closure decision on a query window's best candidate.

Three pieces of evidence, in this order, each able to reject:

* ``sequence``: the matching stage's decision (:class:`~.acceptance.Acceptor`: sequence score,
  ratio test, k-of-m agreement); None when there is no sequence evidence (the fleet store's
  candidates, which are ranked after the map's);
* ``distance``: ``node.accept_distance``, an optional gate on the best candidate's
  single-window distance (off when <= 0). Without sequence evidence it is the only test, so a
  store candidate is accepted only when the gate is on and holds;
* ``verified``: geometric verification of the best candidate (None when verification is off).

A window is *accepted* when the first two hold and a *loop closure* (what a SLAM back-end
should add) when it is accepted and, with verification on, verified. The node
(:meth:`~vdna_pr_ros.pipeline.live.LivePipeline`), the offline evaluation and the scoring of
live runs all decide through :func:`decide` or :func:`loop_closure`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: Which evidence settled a decision: the test that rejected it, or the last one it passed
#: ('sequence_fallback': verification could not run and the stricter sequence test decided).
EVIDENCE = ('none', 'sequence', 'distance', 'verification', 'sequence_fallback')


@dataclass(frozen=True)
class LoopDecision:
    """Whether a window's best candidate is accepted and a loop closure, and what decided."""

    accepted: bool
    #: Accepted and, with verification on, verified.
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
           verified: bool | None = None) -> LoopDecision:
    """
    Decide on one window's best candidate (evidence as in the module docstring).

    ``distance``: its single-window distance (None: outside the single-window shortlist);
    ``origin``: ``'map'`` or ``'store'``, None when the window has no candidate; ``gate``:
    ``node.accept_distance``.
    """
    accepted, decided_by = _accept(sequence, distance, origin, gate)
    if accepted and verified is not None:
        decided_by = 'verification'
    return LoopDecision(bool(accepted), bool(loop_closure(accepted, verified)), decided_by)


def loop_closure(accepted, verified):
    """Return accepted and, when ``verified`` is not None (verification on), verified."""
    if verified is None:
        return accepted
    return np.logical_and(accepted, verified) if np.ndim(accepted) else accepted and verified


def accept_best(distances: Sequence[float], gate: float) -> np.ndarray:
    """
    Return the accepted flags of plain rankings' best candidates (no sequence test).

    ``distances``: each query's best distance; not finite when the query has no candidate.
    """
    return np.array([decide(True, float(d), 'map' if np.isfinite(d) else None, gate).accepted
                     for d in np.asarray(distances, np.float64)], bool)
