"""
What a map must store per entry for dense verification in the decision (a study, Nordland).

Dense verification (:mod:`vdna_pr_ros.verification.dense`) needs each map entry's grid
descriptors. Stored as the backbone computes them (``expanded_conv_12/expand``, 576 channels
x 14 x 14, plus the finer ``expanded_conv_6/expand`` for refinement) they cost about 0.5 MB per
entry; this study measures what smaller forms keep: the coarse layer alone (no refinement: it
is one of the VDNA layers, so the node has it already), and its channels projected to D
dimensions by a fixed random orthonormal matrix (Johnson-Lindenstrauss; float16).

For every window of a ``vdna-pr-eval --verify --json`` run (its rank 1 and correctness), each
of the window's L frame pairs is dense-verified with each variant and its inliers and spread
kept. A window closes when at least m of its L pairs have >= t inliers (and the spread test
holds). On the training part the smallest t with no wrong closure is chosen per variant and m
(100 % precision on the calibration part, as the map's thresholds are calibrated); the
validation part is then scored with the training part's (variant, m, t), once.

Usage: python bench/study_dense_storage.py TRAIN.json VAL.json [--out FILE.md]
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

from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.verification import dense_evidence, dense_features_batch, DenseParams  # noqa
from vdna_pr_ros.verification.dense_describer import projection  # noqa: E402

COARSE, FINE = 'expanded_conv_12/expand', 'expanded_conv_6/expand'
PARTS = {'val': 1904, 'train': 1424}
L = 5
#: (name, refine on the fine layer, projected dimensions or 0 = as computed)
VARIANTS = [('coarse + fine, 576 ch (today)', True, 0), ('coarse only, 576 ch', False, 0),
            ('coarse only, 128 dims', False, 128), ('coarse only, 64 dims', False, 64),
            ('coarse only, 32 dims', False, 32)]


def activations(backbone, paths: list[Path]):
    """Both layers (B, C, P) of every image, and the images' sizes."""
    coarse, fine, sizes = [], [], []
    for b in tqdm(range(0, len(paths), 16), desc='backbone', leave=False):
        imgs = [read_image_file(p) for p in paths[b:b + 16]]
        c, f = backbone.forward(imgs)
        coarse.append(np.asarray(c, np.float32))
        fine.append(np.asarray(f, np.float32))
        sizes += [(im.shape[1], im.shape[0]) for im in imgs]
    return np.concatenate(coarse), np.concatenate(fine), sizes


def variant_features(acts, refine: bool, dims: int) -> list:
    """Dense features of one variant (projected channels stored as float16)."""
    coarse, fine, sizes = acts
    if dims:
        coarse = np.einsum('bcp,cd->bdp', coarse, projection(coarse.shape[1], dims))
        coarse = coarse.astype(np.float16).astype(np.float32)
    return dense_features_batch(coarse, sizes, fine if refine else None)


def evidence(query: list, ref: list, top1: np.ndarray, params: DenseParams) -> np.ndarray:
    """(windows, L, 2) inliers and spread of each window pair of each window's rank 1."""
    out = np.zeros((len(top1), L, 2))
    for q, e in enumerate(tqdm(top1, desc='verifying', leave=False)):
        for k in range(L):
            ev = dense_evidence(query[q + L - 1 - k], ref[int(e) + L - 1 - k], params)
            out[q, k] = ev.inliers, ev.spread
    return out


def closes(ev: np.ndarray, m: int, t: int, spread: float) -> np.ndarray:
    """Windows with at least ``m`` pairs of >= ``t`` inliers and the spread."""
    return (((ev[..., 0] >= t) & (ev[..., 1] >= spread)).sum(1)) >= m


def calibrate(ev: np.ndarray, correct: np.ndarray, m: int, spread: float) -> int:
    """Smallest inlier threshold with no wrong closure on this part."""
    for t in range(1, int(ev[..., 0].max()) + 2):
        if not (closes(ev, m, t, spread) & ~correct).any():
            return t
    return int(ev[..., 0].max()) + 1


def part_evidence(backbone, data: Path, results: str, part: str):
    """(per-variant evidence, correctness) of every window of one part."""
    doc, scores = load_evidence(results, 'study_dense_storage')
    correct = np.asarray(scores['rank1_correct'], bool)
    top1 = np.asarray(doc['per_query']['top_k_indices'])[:, 0]
    start, n = PARTS[part], len(correct) + L - 1
    acts = [activations(backbone, sorted((data / s).iterdir())[start:start + n])
            for s in ('winter', 'summer')]
    params = DenseParams(min_inliers=1, min_spread=0.0)
    ev = {name: evidence(variant_features(acts[0], refine, dims),
                         variant_features(acts[1], refine, dims), top1, params)
          for name, refine, dims in tqdm(VARIANTS, desc=part, leave=False)}
    return ev, correct


def bytes_per_entry(refine: bool, dims: int) -> int:
    """Storage of one entry's dense features (float16; 14 x 14 coarse, 28 x 28 fine)."""
    return 2 * (196 * (dims or 576) + (784 * 192 if refine else 0))


def main() -> int:
    """Measure every variant on both parts; choose on training, score validation once."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('train', help='vdna-pr-eval --verify --json of the Nordland training part')
    p.add_argument('val', help='the same of the validation part')
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--out', default='')
    args = p.parse_args()
    data = Path(args.shared) / 'data' / 'nordland_64x32'
    backbone = mobilenet(args.shared, [COARSE, FINE])
    train, c_train = part_evidence(backbone, data, args.train, 'train')
    val, c_val = part_evidence(backbone, data, args.val, 'val')
    spread = DenseParams().min_spread
    rows = ['| stored per entry | kB | m of 5 | t (train) | train: closes, right, recall | '
            'validation: closes, right, recall |', '|---|---:|---:|---:|---|---|']
    for name, refine, dims in VARIANTS:
        for m in range(1, L + 1):
            t = calibrate(train[name], c_train, m, spread)
            cells = []
            for ev, correct in ((train[name], c_train), (val[name], c_val)):
                ok = closes(ev, m, t, spread)
                cells.append(f'{int(ok.sum())}, {int((ok & correct).sum())}, '
                             f'{100 * (ok & correct).sum() / len(ok):.1f} %')
            rows.append(f'| {name} | {bytes_per_entry(refine, dims) / 1e3:.0f} | {m} | {t} | '
                        f'{cells[0]} | {cells[1]} |')
    text = (f'# Dense verification: what a map stores per entry (Nordland)\n\n'
            f'Windows: training {len(c_train)} (rank 1 right {100 * c_train.mean():.1f} %), '
            f'validation {len(c_val)} ({100 * c_val.mean():.1f} %). A window closes when >= m '
            f'of its {L} pairs reach t inliers and spread {spread}; t is the smallest with no '
            f'wrong closure on the training part. Recall: closed and right over all windows '
            f'(every window has a true place). Load average {load_average()}.\n\n'
            + '\n'.join(rows)
            + f'\n\nCommand: `python bench/study_dense_storage.py {args.train} {args.val}`\n')
    return publish(text, args.out)


if __name__ == '__main__':
    sys.exit(main())
