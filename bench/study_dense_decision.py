"""
What dense verification would add to the loop-closure decision on 64x32 frames (a study).

Nordland's frames are too small for ORB (``not_verifiable``), so the decision falls back to the
ratio alone. This study takes a ``vdna-pr-eval --verify --json`` run of a Nordland part (the
windows' rank 1, ratio and correctness) and dense-verifies each window's rank 1 on the
backbone's own activation maps (:mod:`vdna_pr_ros.verification.dense`, its defaults: chosen on
the Nordland training part), the newest frame pair only or each of the window's L pairs. It
reports the recall at 100 % and 99 % precision of three decisions, each swept over the ratio:

- ``ratio``: the current rule (every window not verifiable);
- ``dense``: closes only windows whose rank 1 dense-verifies;
- ``dense or fallback``: dense-verified, or the ratio within the fallback threshold.

Usage: python bench/study_dense_decision.py RESULTS.json [--part val|train] [--pairs newest|window]
       [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

from _common import load_average, passive_openmp, SHARED, write_result

passive_openmp(blas_threads='1')

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.backbones import build_backbone  # noqa: E402
from vdna_pr_ros.config import BackboneConfig  # noqa: E402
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


def main() -> int:
    """Dense-verify every window's rank 1 and score the three decisions."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('results', help='vdna-pr-eval --verify --json of a Nordland part')
    p.add_argument('--part', default='val', choices=list(PARTS))
    p.add_argument('--pairs', default='newest', choices=('newest', 'window'))
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--out', default='')
    args = p.parse_args()
    doc = json.loads(Path(args.results).read_text())
    scores = doc['extra']['verification']
    ratio = np.asarray(scores['acceptance_score'], np.float64)
    correct = np.asarray(scores['rank1_correct'], bool)
    top1 = np.asarray(doc['per_query']['top_k_indices'])[:, 0]
    data = Path(args.shared) / 'data' / 'nordland_64x32'
    start = PARTS[args.part]
    n = len(ratio) + L - 1
    files = sorted((data / 'winter').iterdir())[start:start + n]
    summer = sorted((data / 'summer').iterdir())[start:start + n]
    backbone = build_backbone(BackboneConfig(
        kind='onnx', weights=str(Path(args.shared) / 'models' / 'mobilenet_v2_1.0_224.onnx'),
        layers=[COARSE, FINE], threads=1))
    query, ref = describe(backbone, files), describe(backbone, summer)
    params = DenseParams()
    offsets = range(1) if args.pairs == 'newest' else range(L)
    dense = np.array([any(verify_dense(query[q + L - 1 - k], ref[int(e) + L - 1 - k],
                                       params).verified for k in offsets)
                      for q, e in enumerate(tqdm(top1, desc='verifying', leave=False))])
    has_pos = np.ones(len(ratio), bool)
    rules = {'ratio (today: not verifiable, fallback)': np.ones(len(ratio), bool),
             'dense only': dense,
             'dense or fallback': dense | (ratio <= DEFAULT_FALLBACK_RATIO)}
    rows = ['| decision | windows closed (any ratio) | of them right | R@100%P | R@99%P |',
            '|---|---:|---:|---:|---:|']
    for name, allowed in rules.items():
        score = np.where(allowed, ratio, np.inf)
        r100, _ = recall_at_precision(score, correct, has_pos, 1.0)
        r99, _ = recall_at_precision(score, correct, has_pos, 0.99)
        rows.append(f'| {name} | {int(allowed.sum())} | {int((allowed & correct).sum())} | '
                    f'{100 * r100:.1f} | {100 * r99:.1f} |')
    table = '\n'.join(rows)
    text = (f'# Dense verification in the decision: Nordland {args.part} part, {args.pairs} '
            f'pair(s)\n\n{len(ratio)} windows, rank 1 right for {100 * correct.mean():.1f} %; '
            f'dense defaults {params}; load average {load_average()}.\n\n{table}\n\n'
            f'Command: `python bench/study_dense_decision.py {args.results} --part {args.part} '
            f'--pairs {args.pairs}`\n')
    print(text)
    if args.out:
        write_result(args.out, text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
