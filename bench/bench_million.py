#!/usr/bin/env python3
"""
Million-entry map search on compact descriptors: IVF-PQ shortlist + exact re-ranking.

Data: the real full window descriptors that ``bench/bench_compact_recall.py`` cached (four
traverses of the shared data through the shared MobileNetV2, vdna-quantile, L = 5) are
projected with a compact projection fitted on one map traverse (``--fit-on``), giving
``R`` real compact vectors. Entry ``j`` is ``normalise(R[a] + s (R[b] - R[c]))`` with seeded
random ``a, b, c``: real descriptors displaced along real between-place differences, so the
synthetic map keeps the real descriptors' anisotropy instead of being isotropic noise.
Queries are ``normalise(entry + s_q (R[b'] - R[c']))`` of random entries (revisits).

Index: :class:`~vdna_pr_ros.maps.search.SearchIndex` with ``projection='none'``,
``codes='pq'`` (IVF-PQ, ``--pq-bytes`` per entry), ``storage='float16'`` (the compact vectors
kept for the exact re-ranking of the ``--rerank`` shortlist). Reported: single-query latency
(p50 / p95 over ``--queries`` queries, after warm-up), bytes per entry (the serialised index
over the entry count: PQ codes, ids, float16 vectors, centroids and tables), top-1 agreement
with exact float32 search over the same compact vectors (``faiss.knn``), whether the exact
top-1 is the query's source entry, and build time (training + filling).

Threads: ``--threads`` (default 1: single queries gain nothing from more on a busy CPU).

Example: ``nice -n 5 .venv/bin/python bench/bench_million.py --out bench/results/million.md``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import time

import _common  # first: this checkout on sys.path, the environment

_common.passive_openmp()

import faiss  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.maps.compact import fit_projection  # noqa: E402
from vdna_pr_ros.maps.search import SearchIndex  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--real', type=Path, default=Path('runs/compact/real_descriptors.npz'))
    p.add_argument('--fit-on', default='Nordland/map',
                   help='cached traverse the projection is fitted on (default Nordland/map)')
    p.add_argument('--entries', type=int, default=1_000_000)
    p.add_argument('--dim', type=int, default=256, help='compact dimension (default 256)')
    p.add_argument('--whiten', type=float, default=0.5)
    p.add_argument('--spread', type=float, default=0.3, help='entry displacement s')
    p.add_argument('--query-spread', type=float, default=0.15, help='query displacement s_q')
    p.add_argument('--queries', type=int, default=500)
    p.add_argument('--k', type=int, default=5)
    p.add_argument('--nlist', type=int, default=1024)
    p.add_argument('--nprobe', type=int, default=16)
    p.add_argument('--rerank', type=int, default=100)
    p.add_argument('--pq-bytes', type=int, default=32)
    p.add_argument('--kmeans-points', type=int, default=64,
                   help='k-means training points per cell (default 64)')
    p.add_argument('--threads', type=int, default=1)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', type=Path, default=None, help='also write the table here')
    return p.parse_args(argv)


def _normalise(x: np.ndarray) -> np.ndarray:
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    return x


def displaced(real: np.ndarray, base: np.ndarray, spread: float,
              rng: np.random.Generator) -> np.ndarray:
    """``normalise(base + spread * (R[b] - R[c]))`` for random rows b, c of ``real``."""
    b, c = rng.integers(0, len(real), (2, len(base)))
    return _normalise(base + spread * (real[b] - real[c]))


def make_entries(real: np.ndarray, n: int, spread: float, seed: int) -> np.ndarray:
    """Generate the synthetic map in seeded chunks (bounded temporaries)."""
    out = np.empty((n, real.shape[1]), np.float32)
    step = 65536
    for start in tqdm(range(0, n, step), desc='entries', unit='chunk'):
        rng = np.random.default_rng([seed, start])
        a = rng.integers(0, len(real), min(step, n - start))
        out[start:start + len(a)] = displaced(real, real[a], spread, rng)
    return out


def timed_queries(index: SearchIndex, queries: np.ndarray, k: int) -> tuple[np.ndarray, list]:
    """Search one query at a time; return the top-k ids and the seconds of each."""
    for q in queries[:20]:  # warm-up: page in the inverted lists and the tables
        index.search(q[None], k)
    ids, times = [], []
    for q in queries:
        start = time.perf_counter()
        _, idx = index.search(q[None], k)
        times.append(time.perf_counter() - start)
        ids.append(idx[0])
    return np.stack(ids), times


def main(argv: list[str] | None = None) -> int:
    """Build the index, time it, and print the Markdown table."""
    args = parse_args(argv)
    faiss.omp_set_num_threads(args.threads)
    cached = np.load(args.real)
    proj = fit_projection(cached[args.fit_on], args.dim, args.whiten)
    real = np.concatenate([proj.apply(cached[k]) for k in cached.files])
    print(f'{len(real)} real windows from {cached.files}; projection {proj.describe()}')
    start = time.perf_counter()
    entries = make_entries(real, args.entries, args.spread, args.seed)
    gen_s = time.perf_counter() - start
    rng = np.random.default_rng([args.seed, 1])
    src = rng.choice(args.entries, args.queries, replace=False)
    queries = displaced(real, entries[src].copy(), args.query_spread, rng)
    index = SearchIndex(proj.out_dim, kind='approx', train_size=2, rerank=args.rerank,
                        projection='none', codes='pq', pq_bytes=args.pq_bytes,
                        storage='float16', nlist=args.nlist, nprobe=args.nprobe,
                        kmeans_points_per_cell=args.kmeans_points, retrain_growth=None)
    start = time.perf_counter()
    index.add(entries)
    build_s = time.perf_counter() - start
    ids, times = timed_queries(index, queries, args.k)
    _, exact = faiss.knn(queries, entries, 1)
    agree = float(np.mean(ids[:, 0] == exact[:, 0]))
    source = float(np.mean(exact[:, 0] == src))
    per_entry = len(faiss.serialize_index(index._approx)) / args.entries
    p50, p95 = (1e3 * float(np.percentile(times, q)) for q in (50, 95))
    load = os.getloadavg()
    lines = [
        '| entries | dim | codes | nlist / nprobe / rerank | p50 ms | p95 ms | bytes per entry '
        '| top-1 = exact | exact top-1 = source | build s | data s | load avg |',
        '|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---|',
        f'| {args.entries} | {proj.out_dim} | IVF-PQ {args.pq_bytes} B + float16 re-rank '
        f'| {args.nlist} / {args.nprobe} / {args.rerank} | {p50:.2f} | {p95:.2f} '
        f'| {per_entry:.0f} | {100 * agree:.1f}% | {100 * source:.1f}% | {build_s:.0f} '
        f'| {gen_s:.0f} | {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} |']
    text = '\n'.join(lines)
    print(text)
    if args.out:
        args.out.write_text(f'`{" ".join(sys.argv)}`, {args.threads} thread(s)\n\n{text}\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
