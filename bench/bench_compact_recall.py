#!/usr/bin/env python3
"""
Recall of compact descriptors (PCA + whitening, fitted on the map traverse) vs the full ones.

Datasets and features come from ``config/bench_shared.yaml`` (Gardens Point day_right map /
day_left queries, +-2 frames; Nordland validation part, summer map / winter queries, +-1
frame); the descriptor is the default method (``vdna-quantile``, all neurons, L = 5). For every
compact dimension ``d`` and whitening exponent, the projection is fitted on the map windows
only (no labels, no queries), then map and queries go through the same
:meth:`~vdna_pr_ros.maps.compact.CompactProjection.apply`. Search is exact L2 in both spaces.
``d`` is capped by the map's rank (n windows span n - 1 directions): the table shows the
dimension actually kept. Pick settings on Nordland; Gardens Point is reported, not used.

The full window descriptors of all four traverses are also written to ``--real-out`` (an
``.npz``), the real descriptors that ``bench/bench_million.py`` builds its map from.

Example: ``nice -n 5 .venv/bin/python bench/bench_compact_recall.py --out
bench/results/compact_recall.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
import sys
import time

import _common  # first: this checkout on sys.path, the environment

_common.passive_openmp()

import numpy as np  # noqa: E402

from vdna_pr_ros.backbones import build_backbone  # noqa: E402
from vdna_pr_ros.benchmark.data import method_config, prepare_dataset  # noqa: E402
from vdna_pr_ros.benchmark.spec import load_bench  # noqa: E402
from vdna_pr_ros.evaluation.ground_truth import gt_from_frame_tolerance  # noqa: E402
from vdna_pr_ros.evaluation.recall import evaluate_ranking  # noqa: E402
from vdna_pr_ros.features.windows import window_frame_ids  # noqa: E402
from vdna_pr_ros.maps.compact import fit_projection  # noqa: E402
from vdna_pr_ros.maps.search import exact_knn  # noqa: E402
from vdna_pr_ros.methods import build_method  # noqa: E402


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(',') if v.strip()]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--bench', default='config/bench_shared.yaml',
                   help='benchmark YAML giving the datasets (default: config/bench_shared.yaml)')
    p.add_argument('--cache-dir', default='runs/compact/cache',
                   help='feature caches (default: runs/compact/cache)')
    p.add_argument('--dims', type=lambda t: [int(v) for v in _floats(t)],
                   default=[64, 128, 256, 512], help='compact dimensions (default 64,...,512)')
    p.add_argument('--whiten', type=_floats, default=[0.0, 0.5, 1.0],
                   help='whitening exponents (default 0,0.5,1)')
    p.add_argument('--real-out', type=Path, default=Path('runs/compact/real_descriptors.npz'),
                   help='where to write the full real window descriptors')
    p.add_argument('--out', type=Path, default=None, help='also write the table here')
    return p.parse_args(argv)


def recall(db: np.ndarray, queries: np.ndarray, gt) -> tuple[float, float]:
    """R@1 and R@5 (%) over the queries that have a positive, exact L2 search."""
    dist, idx = exact_knn(db, queries, 5)
    rec, _ = evaluate_ranking(idx, dist, gt, [1, 5])
    values = rec.to_dict()['with_positive']
    return 100 * values['1'], 100 * values['5']


def dataset_rows(spec, ds, backbone, args) -> tuple[list[list], dict]:
    """Rows of one dataset (full first) and its full window descriptors."""
    run = prepare_dataset(spec, ds, backbone)
    seq_len = spec.config.vdna.seq_len
    method = build_method(method_config(spec.methods[0]), run.calibration.meta())
    method.fit(run.map_feats)
    db = method.window_descriptors(run.map_feats, seq_len)
    queries = method.window_descriptors(run.query_feats, seq_len)
    gt = gt_from_frame_tolerance(window_frame_ids(len(run.query_feats), seq_len),
                                 window_frame_ids(len(run.map_feats), seq_len), ds.tolerance)
    rows = [[ds.name, 'full', db.shape[1], '-', *recall(db, queries, gt), '-']]
    for dim in args.dims:
        for whiten in args.whiten:
            start = time.perf_counter()
            proj = fit_projection(db, dim, whiten)
            fit_s = time.perf_counter() - start
            rows.append([ds.name, 'compact', f'{proj.out_dim} (asked {dim})', whiten,
                         *recall(proj.apply(db), proj.apply(queries), gt), f'{fit_s:.1f}'])
            print(' | '.join(str(v) for v in rows[-1]), flush=True)
    return rows, {'map': db, 'query': queries}


def main(argv: list[str] | None = None) -> int:
    """Run every dataset and print the Markdown table."""
    args = parse_args(argv)
    spec = load_bench(args.bench)
    quantile = [m for m in spec.methods if m.method == 'vdna-quantile' and m.selection == 'all']
    spec = dataclasses.replace(spec, methods=quantile[:1], cache_dir=args.cache_dir)
    backbone = build_backbone(spec.config.backbone)
    table, real = [], {}
    for ds in spec.datasets:
        rows, descs = dataset_rows(spec, ds, backbone, args)
        table += rows
        real.update({f'{ds.name}/{k}': v for k, v in descs.items()})
    args.real_out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.real_out, **real)
    lines = ['| dataset | descriptor | dims kept | whiten | R@1 | R@5 | fit s |',
             '|---|---|---|---|---:|---:|---:|']
    for name, kind, dims, whiten, r1, r5, fit_s in table:
        lines.append(f'| {name} | {kind} | {dims} | {whiten} | {r1:.1f} | {r5:.1f} | {fit_s} |')
    text = '\n'.join(lines)
    print(text)
    if args.out:
        args.out.write_text(f'`{" ".join(sys.argv)}`\n\n{text}\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
