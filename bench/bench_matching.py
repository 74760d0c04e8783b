"""
Per-frame cost of the matching stage at a 10,000-entry map, side by side with the search.

The map: the shared Gardens Point map descriptors (``bench/study_features.py``, vdna-quantile,
9344 x 4 = 37376 dims) tiled with noise to ``--entries``; the queries: the day_left windows in
stream order, so shortlists and sequences look like real ones. Per query window the loop times
(1) query normalisation (running statistics), (2) the search over the normalised map (the
node's index: ``auto`` -> approximate above 5000 entries), (3) sequence scoring + acceptance,
with the very :class:`~vdna_pr_ros.matching.stream.MatchingStream` the node uses.

    OMP_WAIT_POLICY=PASSIVE python bench/bench_matching.py --out bench/results/matching_cost.md
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
import sys
import time

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np


from vdna_pr_ros.config import MatchingConfig  # noqa: E402
from vdna_pr_ros.maps.search import SearchIndex  # noqa: E402
from vdna_pr_ros.matching.stream import map_statistics, MatchingStream  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Time each stage per query window; write a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument('--descriptors', default='runs/study/gp-vdna-quantile-all-L5')
    p.add_argument('--entries', type=int, default=10000)
    p.add_argument('--normalisations', nargs='+', default=['center', 'standardise', 'whiten:128'])
    p.add_argument('--sequence-length', type=int, default=MatchingConfig().sequence_length)
    p.add_argument('--out', required=True)
    args = p.parse_args(argv)
    import faiss
    faiss.omp_set_num_threads(1)
    folder = Path(args.descriptors)
    base, queries = np.load(folder / 'map.npy'), np.load(folder / 'query.npy')
    rng = np.random.default_rng(0)
    reps = -(-args.entries // len(base))
    tiled = np.tile(base, (reps, 1))[:args.entries]
    tiled = tiled + rng.normal(0, 0.2 * float(base.std()), tiled.shape).astype(np.float32)
    tiled[:len(base)] = base
    rows = []
    for norm in args.normalisations:
        cfg = dataclasses.replace(MatchingConfig(), normalisation=norm,
                                  sequence_length=args.sequence_length)
        stream = MatchingStream(cfg, map_statistics(cfg, tiled))
        vectors = stream.normalise_map(tiled)
        t0 = time.perf_counter()
        index = SearchIndex(vectors.shape[1], kind='auto', auto_threshold=5000)
        index.add(vectors)
        build = time.perf_counter() - t0
        times = {'normalise': [], 'search': [], 'sequence+accept': []}
        found = []

        def search(q, n):
            t = time.perf_counter()
            out = index.search(q, n)
            times['search'].append(time.perf_counter() - t)
            return out
        for q in queries:
            t = time.perf_counter()
            nq = stream.normalise(q)
            times['normalise'].append(time.perf_counter() - t)
            t = time.perf_counter()
            res = stream.match(nq, search, len(vectors))
            times['sequence+accept'].append(time.perf_counter() - t - times['search'][-1])
            found.append(int(res.sequence.entries[0]))
        r1 = float(np.mean(np.abs(np.array(found) - np.arange(len(queries))) <= 2))
        med = {k: 1e3 * float(np.median(v[5:])) for k, v in times.items()}
        p95 = {k: 1e3 * float(np.percentile(v[5:], 95)) for k, v in times.items()}
        rows.append((norm, vectors.shape[1], build, med, p95, r1))
        print(norm, med, p95, f'R@1 {r1:.3f}', flush=True)
    load = os.getloadavg()
    lines = [f'{args.entries} entries of dim {tiled.shape[1]} ({len(base)} real Gardens Point '
             f'entries + noisy copies), {len(queries)} day_left query windows in order, '
             f'D = {args.sequence_length}, shortlist {MatchingConfig().shortlist}, faiss 1 '
             f'thread; load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}', '',
             '| normalisation | searched dim | index build s | normalise ms p50 / p95 | '
             'search ms p50 / p95 | sequence + acceptance ms p50 / p95 | matching stage total '
             'p50 (excl. search) | R@1 (+-2) |', '|---|---:|---:|---:|---:|---:|---:|---:|']
    for norm, dim, build, med, p95, r1 in rows:
        own = med['normalise'] + med['sequence+accept']
        lines.append(f'| {norm} | {dim} | {build:.1f} | {med["normalise"]:.2f} / '
                     f'{p95["normalise"]:.2f} | {med["search"]:.2f} / {p95["search"]:.2f} | '
                     f'{med["sequence+accept"]:.2f} / {p95["sequence+accept"]:.2f} | {own:.2f} | '
                     f'{100 * r1:.1f} |')
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text('\n'.join(lines) + '\n')
    print('\n'.join(lines))
    return 0


if __name__ == '__main__':
    sys.exit(main())
