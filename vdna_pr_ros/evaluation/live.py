"""
Scoring a live run: the node's candidates documents against the ground truth.

The demo (``vdna-pr-demo``), the benchmark of the node and the cross-process tests replay
frames into a running node (:mod:`vdna_pr_ros.ros.replay`) and hand what came back here: the
window ground truth of the replayed frames (the rule of ``vdna-pr-eval``), live Recall@N, and
the node's decision scored at its operating point by :mod:`.operating` (the documents'
``accepted`` and, with verification on, their ``loop_closure`` block). :class:`LiveSummary` is the
typed result; :meth:`LiveSummary.to_dict` and :func:`format_summary` are its faces.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation.ground_truth import (GroundTruth, gt_from_frame_tolerance,
                                                 window_ground_truth)
from vdna_pr_ros.evaluation.operating import operating_precision, OperatingPrecision
from vdna_pr_ros.evaluation.recall import recall_at_n, RecallResult

#: The node's /diagnostics counters a summary reports.
NODE_COUNTERS = ('received', 'processed', 'dropped_frames', 'rejected_messages', 'map_size',
                 'window_resets_gap', 'window_resets_backwards')
#: The N of the live Recall@N.
LIVE_NS = (1, 5, 10)


def ranked_entries(docs: Sequence[dict], k: int) -> np.ndarray:
    """Return (queries, k) entry numbers of the documents' candidates, padded with -1."""
    out = np.full((len(docs), k), -1, np.int64)
    for row, doc in enumerate(docs):
        entries = [c['entry'] for c in doc['candidates'][:k]]
        out[row, :len(entries)] = entries
    return out


def query_windows(docs: Sequence[dict], frame_of: dict[int, int], full: bool) -> np.ndarray:
    """(docs, L) replayed frame numbers of each document's window (-1: not replayed)."""
    if not full:
        return np.array([[frame_of.get(d['header']['stamp_ns'], -1)] for d in docs], np.int64)
    rows = [[frame_of.get(s, -1) for s in d['window']['stamps_ns']] for d in docs]
    out = np.full((len(rows), max(len(r) for r in rows)), -1, np.int64)
    for i, row in enumerate(rows):
        out[i, :len(row)] = row
    return out


def live_ground_truth(docs: Sequence[dict], frame_of: dict[int, int], map_frames: np.ndarray,
                      tolerance: int | None,
                      frame_gt: GroundTruth | None = None) -> tuple[list[dict], GroundTruth]:
    """
    Window ground truth of the live documents whose stamp was replayed, and those documents.

    ``map_frames`` (entries, L), a map's ``frame_indices``: a map entry is a positive when any
    of its frames is within ``tolerance`` frames (or, given ``frame_gt`` over replayed query
    frames x map frames, is a positive) of any frame of the query window, the rule of
    ``vdna-pr-eval``. A 1-D array of newest frames compares newest frames only.
    """
    docs = [d for d in docs if d['header']['stamp_ns'] in frame_of]
    if not docs:
        raise DatasetError('no candidates document matches a replayed stamp')
    map_windows = np.asarray(map_frames, np.int64)
    full = map_windows.ndim == 2
    map_windows = map_windows if full else map_windows[:, None]
    windows = query_windows(docs, frame_of, full)
    if frame_gt is None:
        n_query, n_map = max(frame_of.values()) + 1, int(map_windows.max()) + 1
        frame_gt = gt_from_frame_tolerance(np.arange(n_query), np.arange(n_map), tolerance,
                                           report=False)
    return docs, window_ground_truth(frame_gt, windows, map_windows)


def live_recall(docs: Sequence[dict], frame_of: dict[int, int], map_frames: np.ndarray,
                tolerance: int | None, ns: Sequence[int] = LIVE_NS,
                frame_gt: GroundTruth | None = None) -> RecallResult:
    """Recall@N of the live documents (ground truth: :func:`live_ground_truth`)."""
    docs, gt = live_ground_truth(docs, frame_of, map_frames, tolerance, frame_gt)
    return recall_at_n(ranked_entries(docs, max(ns)), gt, ns=ns)


def _verdict(query: np.ndarray, entry_frames: np.ndarray, tolerance: int | None,
             frame_gt: GroundTruth | None) -> str:
    """'correct' / 'WRONG' of a best candidate as live_ground_truth decides ('' without GT)."""
    if frame_gt is not None:
        q_all, m_all = np.meshgrid(query, entry_frames, indexing='ij')
        return 'correct' if frame_gt.contains(q_all, m_all).any() else 'WRONG'
    if tolerance is not None:
        near = np.abs(query[:, None] - entry_frames[None, :]) <= tolerance
        return 'correct' if near.any() else 'WRONG'
    return ''


def describe_doc(doc: dict, frame_of: dict[int, int], map_frames: np.ndarray,
                 tolerance: int | None, frame_gt: GroundTruth | None = None) -> str:
    """One line per candidates document, for printing live (correct: as live_ground_truth)."""
    q = frame_of.get(doc['header']['stamp_ns'], -1)
    if not doc['candidates']:
        return f'query frame {q:4d}: no searchable entry yet'
    best = doc['candidates'][0]
    entry_frames = np.atleast_1d(np.asarray(map_frames)[best['entry']])
    query = query_windows([doc], frame_of, np.ndim(map_frames) == 2)[0]
    ok = _verdict(query[query >= 0], entry_frames, tolerance, frame_gt)
    flag = 'accepted' if best['accepted'] else 'rejected'
    dist = best['distance'] if best['distance'] is not None else float('nan')
    return (f'query frame {q:4d} -> map frame {int(entry_frames[-1]):4d} (entry '
            f'{best["entry"]:4d}) d={dist:.4f} seq={best["sequence_score"]:.3f} '
            f'ratio={doc["acceptance"]["ratio"]:.3f} {flag:8s} {ok:7s} '
            f'{doc["latency_ms"]["total"]:7.1f} ms')


@dataclass(frozen=True)
class LiveRun:
    """What a replay gathered from the node."""

    docs: list[dict]
    #: Messages on ~/candidates that were not valid documents.
    invalid: int
    #: The node's last /diagnostics values (None when none arrived).
    diagnostics: dict | None
    sent: int
    rate_hz: float
    took_s: float


@dataclass(frozen=True)
class LiveSummary:
    """Recall@N, the decision at the operating point, latency and the node's counters."""

    run: LiveRun
    tolerance_frames: int | None
    ground_truth: str
    #: p50 and p95 of the documents' total latency (None without documents).
    latency_ms: tuple[float, float] | None
    #: None without documents or ground truth.
    recall: RecallResult | None = None
    #: Accepted, and accepted and verified (with verification on), windows scored.
    precision: OperatingPrecision | None = None

    def to_dict(self) -> dict:
        """Return the JSON object ``vdna-pr-demo --json`` writes."""
        run = self.run
        out = {'sent': run.sent, 'rate_hz': run.rate_hz, 'replay_s': round(run.took_s, 2),
               'windows': len(run.docs), 'invalid_documents': run.invalid,
               'tolerance_frames': self.tolerance_frames, 'ground_truth': self.ground_truth}
        if self.latency_ms is not None:
            out['latency_ms'] = dict(zip(('p50', 'p95'), self.latency_ms))
        if run.diagnostics is not None:
            out['node'] = {key: run.diagnostics.get(key) for key in NODE_COUNTERS}
        if self.recall is not None:
            out['recall'] = self.recall.to_dict()
            out.update(_precision_fields(self.precision))
        return out


def _precision_fields(scored: OperatingPrecision) -> dict:
    accepted = scored.accepted.point
    out = {'accepted': accepted.retrieved, 'accepted_precision': accepted.precision}
    if scored.loop_closures is not None:
        closures = scored.loop_closures.point
        out['verified_accepted'] = closures.retrieved
        out['verified_precision'] = closures.precision
    if accepted.with_positive:
        out.update(accepted_recall=accepted.recall, accepted_fraction=accepted.fraction,
                   recall_at_100_precision=scored.accepted.at(1.0).recall)
    return out


def score_documents(docs: Sequence[dict], gt: GroundTruth) -> OperatingPrecision:
    """Score the documents' decisions (rows of ``gt``) at the node's operating point."""
    rows = [i for i, d in enumerate(docs) if d['candidates']]
    correct = np.zeros(len(docs), bool)
    if rows:
        best = np.array([docs[i]['candidates'][0]['entry'] for i in rows], np.int64)
        correct[rows] = gt.contains(np.array(rows, np.int64), best)
    # the documents say whether the node verifies; loop closures are scored only then
    checked = any(docs[i]['verification']['enabled'] for i in rows)
    # a loop closure is the node's decision (verified, or the fallback where it cannot verify;
    # ORB-verified windows close unaccepted too: verify.close_unaccepted)
    closes = np.array([d['loop_closure']['loop_closure'] for d in docs], bool)
    accepted = np.array([d['accepted'] for d in docs], bool)
    return operating_precision(
        [d['acceptance']['ratio'] for d in docs], accepted, correct, gt.has_positive,
        closes if checked else None, 'ratio', (1.0,), closes & ~accepted if checked else None)


def summarise(run: LiveRun, frame_of: dict[int, int], map_frames: np.ndarray,
              tolerance: int | None, frame_gt: GroundTruth | None = None,
              ground_truth: str = '') -> LiveSummary:
    """Score a live run (documents whose stamp is not in ``frame_of`` are not scored)."""
    described = ground_truth or (f'+-{tolerance} frames' if tolerance is not None else '')
    latency = None
    if run.docs:
        total = np.array([d['latency_ms']['total'] for d in run.docs])
        latency = (float(np.percentile(total, 50)), float(np.percentile(total, 95)))
    summary = LiveSummary(run, tolerance, described, latency)
    if not run.docs or (tolerance is None and frame_gt is None):
        return summary
    scored, gt = live_ground_truth(run.docs, frame_of, map_frames, tolerance, frame_gt)
    recall = recall_at_n(ranked_entries(scored, max(LIVE_NS)), gt, ns=LIVE_NS)
    return LiveSummary(run, tolerance, described, latency, recall, score_documents(scored, gt))


def _correct_share(share: float | None) -> str:
    return f', {100 * share:.1f} % of them correct' if share is not None else ''


def _precision_lines(summary: LiveSummary) -> list[str]:
    accepted = summary.precision.accepted.point
    lines = [f'accepted {accepted.retrieved} best matches' + _correct_share(accepted.precision)]
    closures = summary.precision.loop_closures
    if closures is not None:
        decided = Counter(d['loop_closure']['decided_by'] for d in summary.run.docs
                          if d['loop_closure']['loop_closure'])
        lines.append(f'loop closures (to use) {closures.point.retrieved}'
                     + _correct_share(closures.point.precision)
                     + f'; decided by {dict(decided) or "-"}')
    if accepted.with_positive:
        lines.append(f'accepted {100 * accepted.fraction:.1f} % of the windows '
                     f'(recall {100 * accepted.recall:.1f}); recall at 100 % precision '
                     f'{100 * summary.precision.accepted.at(1.0).recall:.1f} (sweeping '
                     'the acceptance ratio)')
    return lines


def format_summary(summary: LiveSummary, label: str = '') -> str:
    """Format the readable end-of-run report."""
    run = summary.run
    # rate 0: an in-order run (vdna-pr-demo --in-order), frames taken as fast as processed
    pace = f'at {run.rate_hz:g} Hz' if run.rate_hz else 'in order (no DDS)'
    lines = [f'== {"live" if run.rate_hz else "in-order"} run: {label}',
             f'sent {run.sent} frames {pace} in {round(run.took_s, 2)} s; '
             f'{len(run.docs)} candidate documents received']
    if summary.recall is not None:
        pct = {n: 100 * r for n, r in summary.recall.recall_all_queries.items()}
        lines.append(f'live Recall@1 {pct[1]:.1f}  Recall@5 {pct[5]:.1f}  Recall@10 '
                     f'{pct[10]:.1f}  (% of {summary.recall.num_queries} query windows, '
                     f'{summary.ground_truth})')
        lines += _precision_lines(summary)
    elif run.docs:
        lines.append('no ground truth given: no recall (see --tolerance-frames, --radius-m, '
                     '--gt-npy, --gt-csv)')
    if summary.latency_ms is not None:
        lines.append(f'latency (message in -> candidates out) p50 {summary.latency_ms[0]:.1f} '
                     f'ms, p95 {summary.latency_ms[1]:.1f} ms')
    if run.diagnostics is not None:
        lines.append('node: ' + ', '.join(f'{k} {run.diagnostics.get(k)}'
                                          for k in NODE_COUNTERS))
    return '\n'.join(lines)
