"""
The dense stage's inlier threshold, calibrated on far windows of the same traverse (Nordland).

A robot closes loops within one run: the map and the query come from the same camera, season
and light, so far places look more alike than across seasons. This study measures, on the
Nordland training part, the dense evidence (:mod:`vdna_pr_ros.verification.dense`, the
product's path: :class:`~vdna_pr_ros.verification.dense_describer.DenseDescriber` on the
backbone's first layer) of

- true windows: each winter window against the summer window of the same place;
- far windows: each window against a window of the *same* traverse 30 to 300 frames away
  (both seasons; 10 s to 100 s of a train at the dataset's 1 Hz sampling).

A window closes when at least m of its L pairs reach t inliers and the spread test; per m
the smallest t that no far window reaches is chosen (with ``--margin`` added), and the true
windows of the training part and of the validation part are scored at that t.

With ``--results TRAIN.json VAL.json`` (``vdna-pr-eval --verify --json`` of both parts) it also
scores the loop-closure rules on each window's rank 1: the ratio fallback alone (today), the
dense stage alone, the dense stage or the fallback, and the fallback corroborated by the dense
stage (at least m pairs at t), each as closes / right / wrong.

Usage: python bench/study_dense_threshold.py [--margin 1] [--results TRAIN.json VAL.json]
       [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

from _common import load_average, mobilenet, passive_openmp, publish, SHARED

passive_openmp(blas_threads='1')

import numpy as np  # noqa: E402
from study_dense_storage import closes  # noqa: E402 (a window closes: m pairs at t)
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.config import VerifyConfig  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.maps.local_features import LocalFeatures  # noqa: E402
from vdna_pr_ros.maps.map_record import DEFAULT_FALLBACK_RATIO  # noqa: E402
from vdna_pr_ros.verification import dense_evidence, DenseParams  # noqa: E402
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer  # noqa
from vdna_pr_ros.verification.verifier import _dense  # noqa: E402

PARTS = {'train': (1424, 1904), 'val': (1904, 2384)}
L = 5
FAR = (30, 300)


def grids(describer, paths: list[Path]) -> list:
    """Dense features of each frame, as the verifier sees them."""
    out = []
    for path in tqdm(paths, desc='grids', leave=False):
        rgb = read_image_file(path)
        grid = describer.extract(rgb)
        size = (rgb.shape[1], rgb.shape[0])
        out.append(_dense(LocalFeatures(np.zeros((0, 2), np.float32),
                                        np.zeros((0, 32), np.uint8), 1.0, size, grid)))
    return out


def window_evidence(query: list, ref: list, pairs: list[tuple[int, int]],
                    params: DenseParams) -> np.ndarray:
    """(windows, L, 2) inliers and spread of each window pair (q, e: newest frames)."""
    out = np.zeros((len(pairs), L, 2))
    for w, (q, e) in enumerate(tqdm(pairs, desc='windows', leave=False)):
        for k in range(L):
            ev = dense_evidence(query[q - k], ref[e - k], params)
            out[w, k] = ev.inliers, ev.spread
    return out


def far_pairs(n: int, rng) -> list[tuple[int, int]]:
    """(q, e) newest frames of windows 30..300 frames apart within ``n`` frames."""
    out = []
    for q in range(L - 1, n):
        for _ in range(2):
            d = int(rng.integers(*FAR)) * (1 if rng.random() < 0.5 else -1)
            e = q + d if L - 1 <= q + d < n else q - d
            if L - 1 <= e < n:
                out.append((q, e))
    return out


def rank1_evidence(results: str, query: list, ref: list, params: DenseParams) -> dict:
    """Return accepted, ratio, correctness and dense evidence of every window's rank 1."""
    doc = json.loads(Path(results).read_text())
    scores = doc['extra']['verification']
    top = np.asarray(doc['per_query']['top_k_indices'])[:, 0]
    pairs = [(q + L - 1, int(e) + L - 1) for q, e in enumerate(top)]
    return {'ev': window_evidence(query, ref, pairs, params),
            'accepted': np.asarray(scores['accepted'], bool),
            'ratio': np.asarray(scores['acceptance_score'], np.float64),
            'correct': np.asarray(scores['rank1_correct'], bool)}


def rule_rows(parts: dict, spread: float, rules: list[tuple[int, int]]) -> list[str]:
    """Markdown rows: per decision rule, closes / right / wrong / recall on each part."""
    rows = ['| decision on rank 1 | ' + ' | '.join(parts) + ' |',
            '|---|' + '---:|' * len(parts)]
    table: dict[str, list[str]] = {}
    for part, r in parts.items():
        fallback = r['accepted'] & (r['ratio'] <= DEFAULT_FALLBACK_RATIO)
        named = {'ratio fallback alone (verify.dense off)': fallback}
        for m, t in rules:
            dense = closes(r['ev'], m, t, spread)
            named[f'dense alone, >= {m} of 5 at {t}'] = dense
            named[f'dense or fallback, >= {m} of 5 at {t}'] = dense | fallback
            named[f'fallback and dense, >= {m} of 5 at {t}'] = dense & fallback
        for name, shut in named.items():
            ok = shut & r['correct']
            table.setdefault(name, []).append(
                f'{int(shut.sum())} / {int(ok.sum())} / {int((shut & ~r["correct"]).sum())} '
                f'({100 * ok.sum() / len(shut):.1f} %)')
    return rows + [f'| {name} | ' + ' | '.join(cells) + ' |' for name, cells in table.items()]


def main() -> int:
    """Calibrate t on far same-traverse windows of the training part; score both parts."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--margin', type=int, default=1)
    p.add_argument('--model', default='', help='RANSAC model (default: verify.dense_model)')
    p.add_argument('--cells', type=float, default=0.0,
                   help='inlier threshold in cells (default: verify.dense_ransac_cells)')
    p.add_argument('--results', nargs=2, default=None, metavar=('TRAIN', 'VAL'))
    p.add_argument('--rules', default='1:44,2:44,3:44',
                   help='m:t pairs of the rank-1 rules (with --results)')
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--out', default='')
    args = p.parse_args()
    data = Path(args.shared) / 'data' / 'nordland_64x32'
    backbone = mobilenet(args.shared)
    cfg = resolve_layer(VerifyConfig(), backbone.layer_names)
    describer = DenseDescriber.from_config(cfg, backbone.layer_names, backbone)
    params = DenseParams.from_config(cfg)
    params = DenseParams(**{**params.__dict__, 'min_inliers_coarse': 1, 'min_spread': 0.0,
                            'model': args.model or params.model,
                            'ransac_cells': args.cells or params.ransac_cells})
    rng = np.random.default_rng(0)
    ev, rank1 = {}, {}
    for index, (part, (lo, hi)) in enumerate(PARTS.items()):
        g = {s: grids(describer, sorted((data / s).iterdir())[lo:hi + L])
             for s in ('summer', 'winter')}
        if args.results:
            rank1[part] = rank1_evidence(args.results[index], g['winter'], g['summer'],
                                         params)
        n = hi - lo
        true = [(q, q) for q in range(L - 1, n)]
        ev[part, 'true'] = window_evidence(g['winter'], g['summer'], true, params)
        if part == 'train':
            far = far_pairs(n, rng)
            ev[part, 'far'] = np.concatenate([window_evidence(g[s], g[s], far, params)
                                              for s in ('summer', 'winter')])
    spread = cfg.dense_min_spread
    rows = ['| m of 5 | t (train far + margin) | far windows closed (train) | '
            'true windows closed: train | validation |', '|---:|---:|---:|---:|---:|']
    for m in range(1, L + 1):
        far = ev['train', 'far']
        stat = np.sort(np.where(far[..., 1] >= spread, far[..., 0], 0), axis=1)[:, -m]
        t = int(stat.max()) + max(1, args.margin)
        cells = [f'{100 * closes(ev[part, "true"], m, t, spread).mean():.1f} %'
                 for part in PARTS]
        rows.append(f'| {m} | {t} | {int(closes(far, m, t, spread).sum())} of {len(far)} | '
                    f'{cells[0]} | {cells[1]} |')
    if rank1:
        rules = [tuple(int(v) for v in r.split(':')) for r in args.rules.split(',')]
        rows += ['', f"Loop-closure rules on each window's rank 1 (from {args.results}): "
                 f'closes / right / wrong (recall over all windows); fallback ratio '
                 f'{DEFAULT_FALLBACK_RATIO}, accepted windows only.', '',
                 *rule_rows(rank1, spread, rules)]
    text = (f'# Dense stage threshold from far windows of the same traverse (Nordland)\n\n'
            f'Product path ({cfg.dense_layer}, {cfg.dense_dims or "all"} channels, '
            f'{params.model} at {params.ransac_cells} cells, spread {spread}); far windows '
            f'{FAR[0]}..{FAR[1]} frames apart '
            f'within each season of the training part; true windows: winter vs summer, same '
            f'place (every window of the part). Margin {args.margin}. Load average '
            f'{load_average()}.\n\n' + '\n'.join(rows)
            + f'\n\nCommand: `python bench/study_dense_threshold.py --margin {args.margin} '
            f'--model {params.model} --cells {params.ransac_cells}'
            + (f' --results {" ".join(args.results)} --rules {args.rules}' if rank1 else '')
            + '`\n')
    return publish(text, args.out)


if __name__ == '__main__':
    sys.exit(main())
