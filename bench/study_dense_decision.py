"""
What dense verification would add to the loop-closure decision on 64x32 frames (a study).

Nordland's frames are too small for ORB (``not_verifiable``), so the decision falls back to the
ratio alone. This study takes a ``vdna-pr-eval --verify --json`` run of a Nordland part (the
windows' rank 1, ratio and correctness) and dense-verifies each window's rank 1 on the
backbone's own activation maps (:mod:`vdna_pr_ros.verification.dense`, its defaults: chosen on
the Nordland training part), the newest frame pair only or each of the window's L pairs. It
reports, per decision rule, the windows it lets close, how many of them are right, and the
recall at 100 % and 99 % precision swept over the ratio:

- the ratio alone (today's rule: every window not verifiable);
- dense-verified on the newest pair;
- dense-verified on at least m of the window's L pairs (m = 1 .. L), alone or with the ratio
  fallback beside it.

Choose a rule on the training part (``--part train``), then score the validation part once.

Usage: python bench/study_dense_decision.py RESULTS.json [--part val|train] [--out FILE.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from _common import load_average, mobilenet, passive_openmp, publish, SHARED

passive_openmp(blas_threads='1')

from closure_evidence import load_evidence  # noqa: E402 (after the thread settings)
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.evaluation.operating import recall_at_precision  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.maps.map_record import DEFAULT_FALLBACK_RATIO  # noqa: E402
from vdna_pr_ros.verification import dense_features_batch, DenseParams, verify_dense  # noqa: E402

COARSE, FINE = 'expanded_conv_12/expand', 'expanded_conv_6/expand'
#: First frame (index in the sorted folder) of each part, as the results table's commands.
PARTS = {'val': 1904, 'train': 1424}
L = 5


def describe(backbone, paths: list[Path]) -> list:
    """Dense features of each image, in batches of 16."""
    out = []
    for b in tqdm(range(0, len(paths), 16), desc='dense features', leave=False):
        imgs = [read_image_file(p) for p in paths[b:b + 16]]
        coarse, fine = backbone.forward(imgs)
        out += dense_features_batch(coarse, [(im.shape[1], im.shape[0]) for im in imgs], fine)
    return out


def _table(rules: dict, ratio: np.ndarray, correct: np.ndarray) -> str:
    """Markdown rows: per rule, windows it lets close, right ones, R@100%P / R@99%P by ratio."""
    has_pos = np.ones(len(ratio), bool)
    rows = ['| decision | windows it lets close | of them right | R@100%P | R@99%P |',
            '|---|---:|---:|---:|---:|']
    for name, allowed in rules.items():
        score = np.where(allowed, ratio, np.inf)
        r100, _ = recall_at_precision(score, correct, has_pos, 1.0)
        r99, _ = recall_at_precision(score, correct, has_pos, 0.99)
        rows.append(f'| {name} | {int(allowed.sum())} | {int((allowed & correct).sum())} | '
                    f'{100 * r100:.1f} | {100 * r99:.1f} |')
    return '\n'.join(rows)


def main() -> int:
    """Dense-verify every window's rank 1 and score the three decisions."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('results', help='vdna-pr-eval --verify --json of a Nordland part')
    p.add_argument('--part', default='val', choices=list(PARTS))
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--out', default='')
    args = p.parse_args()
    doc, scores = load_evidence(args.results, 'study_dense_decision')
    ratio = np.asarray(scores['acceptance_score'], np.float64)
    correct = np.asarray(scores['rank1_correct'], bool)
    top1 = np.asarray(doc['per_query']['top_k_indices'])[:, 0]
    data = Path(args.shared) / 'data' / 'nordland_64x32'
    start, n = PARTS[args.part], len(ratio) + L - 1
    backbone = mobilenet(args.shared, [COARSE, FINE])
    query, ref = (describe(backbone, sorted((data / season).iterdir())[start:start + n])
                  for season in ('winter', 'summer'))
    params = DenseParams()
    # verified[q, k]: the pair k frames before the newest of window q and of its rank 1
    verified = np.array([[verify_dense(query[q + L - 1 - k], ref[int(e) + L - 1 - k],
                                       params).verified for k in range(L)]
                         for q, e in enumerate(tqdm(top1, desc='verifying', leave=False))])
    fallback = ratio <= DEFAULT_FALLBACK_RATIO
    rules = {'ratio alone (today: every window not verifiable)': np.ones(len(ratio), bool),
             'dense, newest pair': verified[:, 0]}
    for m in range(1, L + 1):
        rules[f'dense, >= {m} of {L} pairs'] = verified.sum(1) >= m
        rules[f'dense, >= {m} of {L} pairs, or fallback'] = (verified.sum(1) >= m) | fallback
    text = (f'# Dense verification in the decision: Nordland {args.part} part\n\n'
            f'{len(ratio)} windows, rank 1 right for {100 * correct.mean():.1f} %; dense '
            f'defaults {params}; fallback ratio {DEFAULT_FALLBACK_RATIO}; load average '
            f'{load_average()}.\n\n{_table(rules, ratio, correct)}\n\nCommand: `python '
            f'bench/study_dense_decision.py {args.results} --part {args.part}`\n')
    return publish(text, args.out)


if __name__ == '__main__':
    sys.exit(main())
