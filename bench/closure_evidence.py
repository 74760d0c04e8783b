"""
Why accepted windows did not close a loop: the rank-1 evidence in ``vdna-pr-eval --json``.

``vdna-pr-eval --verify --json F`` stores, per query, its rank 1's verification status, RANSAC
inliers, tentative matches, whether it is right, whether it was accepted and its acceptance
score. This script groups the accepted windows by outcome (verified, or not, and right or
wrong) and prints, per group, the range of inliers, matches and scores: whether a looser rule
(fewer inliers, or a ratio fallback for rejected windows) could close more of the right ones
without closing a wrong one.

Usage: python bench/closure_evidence.py RESULTS.json [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _common  # noqa: F401 (this checkout's package)
import numpy as np


def _span(values: np.ndarray, digits: int = 0) -> str:
    if not len(values):
        return '-'
    lo, mid, hi = np.percentile(values, [0, 50, 100])
    return f'{lo:.{digits}f} / {mid:.{digits}f} / {hi:.{digits}f}'


def evidence_table(scores: dict) -> str:
    """Return a Markdown table of the accepted windows' rank-1 evidence, by outcome."""
    status = np.asarray(scores['rank1_status'])
    correct = np.asarray(scores['rank1_correct'], bool)
    accepted = np.asarray(scores['accepted'], bool)
    inliers = np.asarray(scores['rank1_inliers'])
    matches = np.asarray(scores['rank1_matches'])
    score = np.asarray(scores['acceptance_score'])
    rows = ['| accepted windows | count | inliers (min / median / max) | matches | '
            f'{scores["score"]} |', '|---|---:|---|---|---|']
    for name in sorted(set(status[accepted].tolist())):
        for right in (True, False):
            sel = accepted & (status == name) & (correct == right)
            if sel.any():
                rows.append(f'| {name}, {"right" if right else "wrong"} place | '
                            f'{int(sel.sum())} | {_span(inliers[sel])} | {_span(matches[sel])} '
                            f'| {_span(score[sel], 3)} |')
    return '\n'.join(rows)


def load_evidence(path: str, prog: str) -> tuple[dict, dict]:
    """Return a results file's document and its verification block (one line if unusable)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f'{prog}: cannot read {path!r}: {err}')
    scores = (doc.get('extra') or {}).get('verification') if isinstance(doc, dict) else None
    if not isinstance(scores, dict) or 'rank1_matches' not in scores:
        raise SystemExit(f'{prog}: {path!r} holds no per-query verification evidence; '
                         'expected the --json of a recent vdna-pr-eval --verify')
    return doc, scores


def main() -> int:
    """Print (and optionally write) the evidence table of one results file."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('results', help='a vdna-pr-eval --verify --json file')
    p.add_argument('--out', help='also write the table here (Markdown)')
    args = p.parse_args()
    doc, scores = load_evidence(args.results, 'closure_evidence')
    table = evidence_table(scores)
    print(table)
    if args.out:
        _common.write_result(Path(args.out), f'# Rank-1 evidence of {doc.get("query_source")}'
                             f'\n\n{table}\n\nCommand: `python bench/closure_evidence.py '
                             f'{args.results}`\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
