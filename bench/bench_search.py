#!/usr/bin/env python3
"""
Benchmark map search: single-query latency and top-1 agreement, exact flat vs approximate.

Synthetic descriptors resemble VDNA-PR codes: ``dim / 4`` neurons, each an L2-normalised 4-d
code. Places are random codes; every place yields ``--entries-per-place`` consecutive map
entries (place code + per-entry noise, renormalised per neuron); queries are noisy copies of
randomly chosen entries. Data are generated place by place from seeded generators, so any
entry can be regenerated without storing the map twice.

Memory: the index holds the only copy of the map. Configurations whose float32 vectors would
exceed ``--max-f32-gib`` store them as float16 (``storage='float16'``: 100k x 36864 takes
7.4 GB instead of 14.7 GB); the flat baseline is then an exhaustive float16 scan of the same
store and the exact ground truth is computed on the float16-rounded vectors.

Threads: ``--threads`` (default 2) sets faiss' OpenMP and OpenBLAS pools, and
``OMP_WAIT_POLICY=PASSIVE`` is set unless already given.

Example: ``.venv/bin/python bench/bench_search.py --sizes 10000 --dims 3072``.
"""

from __future__ import annotations

import argparse
import gc
from pathlib import Path
import sys
import time

import _common  # first: this checkout on sys.path, the environment

# Thread pools must be sized, and idle OpenMP threads must sleep rather than spin, before numpy
# and faiss load: on a shared CPU spinning workers turn a 0.5 ms search into 5-10 ms.
_common.passive_openmp(_common.option_value(sys.argv, '--threads', '2'))

import faiss  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.maps.search import SearchIndex  # noqa: E402


def _int_list(text: str) -> list[int]:
    return [int(float(v)) for v in text.split(',') if v.strip()]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--sizes', type=_int_list, default=[10000, 100000],
                   help='map sizes (entries), comma separated (default: 10000,100000)')
    p.add_argument('--dims', type=_int_list, default=[3072, 36864],
                   help='descriptor dimensions, multiples of 4 (default: 3072,36864)')
    p.add_argument('--queries', type=int, default=200,
                   help='queries for agreement and approximate latency (default: 200)')
    p.add_argument('--flat-queries', type=int, default=20,
                   help='single queries timed on the flat index (default: 20)')
    p.add_argument('--k', type=int, default=5, help='neighbours per query (default: 5)')
    p.add_argument('--entries-per-place', type=int, default=10)
    p.add_argument('--entry-noise', type=float, default=0.3,
                   help='per-component noise of map entries around their place (default 0.3)')
    p.add_argument('--query-noise', type=float, default=0.3,
                   help='per-component noise of queries around their entry (default 0.3)')
    p.add_argument('--rerank', type=int, default=100)
    p.add_argument('--reduce-dim', type=int, default=128)
    p.add_argument('--nprobe', type=int, default=32)
    p.add_argument('--projection', choices=('random', 'pca'), default='random')
    p.add_argument('--storage', choices=('auto', 'float32', 'float16'), default='auto')
    p.add_argument('--max-f32-gib', type=float, default=4.0,
                   help='with --storage auto, use float16 above this many GiB (default 4)')
    p.add_argument('--threads', type=int, default=2, help='faiss/BLAS threads (default 2)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', type=Path, default=None,
                   help='also write the Markdown table to this file')
    return p.parse_args(argv)


def place_entries(place: int, dim: int, args: argparse.Namespace) -> np.ndarray:
    """Return the ``entries_per_place`` entries of one place, shaped (epp, dim)."""
    rng = np.random.default_rng([args.seed, dim, place])
    neurons = dim // 4
    code = rng.standard_normal((1, neurons, 4), dtype=np.float32)
    code /= np.linalg.norm(code, axis=2, keepdims=True)
    noise = rng.standard_normal((args.entries_per_place, neurons, 4), dtype=np.float32)
    entries = code + args.entry_noise * noise
    entries /= np.linalg.norm(entries, axis=2, keepdims=True)
    return entries.reshape(args.entries_per_place, dim)


def entries_by_id(ids: np.ndarray, dim: int, args: argparse.Namespace) -> np.ndarray:
    """Regenerate the entries with the given ids."""
    epp = args.entries_per_place
    out = np.empty((len(ids), dim), np.float32)
    for place in np.unique(ids // epp):
        rows = np.flatnonzero(ids // epp == place)
        out[rows] = place_entries(int(place), dim, args)[ids[rows] % epp]
    return out


def make_queries(n: int, dim: int, args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """Noisy copies of randomly chosen entries; return ``(queries, source entry ids)``."""
    rng = np.random.default_rng([args.seed, dim, n, 1])
    src = np.sort(rng.choice(n, size=min(args.queries, n), replace=False))
    q = entries_by_id(src, dim, args).reshape(len(src), dim // 4, 4)
    q += args.query_noise * rng.standard_normal(q.shape, dtype=np.float32)
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    return np.ascontiguousarray(q.reshape(len(src), dim)), src


def build_index(n: int, dim: int, storage: str, args: argparse.Namespace) -> SearchIndex:
    """
    Add the map place by place; the index trains inside the last add, on the whole map.

    This is what ``MapDatabase.index()`` does with a complete map: the projection is centred
    on (or, for PCA, fitted on) ``pca_sample`` evenly spaced entries; k-means runs on every
    entry's reduced vector.
    """
    index = SearchIndex(dim, kind='approx', train_size=n, rerank=args.rerank,
                        reduce_dim=args.reduce_dim, nprobe=args.nprobe, storage=storage,
                        projection=args.projection)
    epp = args.entries_per_place
    n_places = -(-n // epp)
    places_per_chunk = max(1, (256 << 20) // (4 * dim * epp))
    for p0 in tqdm(range(0, n_places, places_per_chunk), desc=f'add {n}x{dim}', leave=False):
        p1 = min(n_places, p0 + places_per_chunk)
        chunk = np.concatenate([place_entries(p, dim, args) for p in range(p0, p1)])
        index.add(chunk[:n - p0 * epp])
    return index


def exact_top1(index: SearchIndex, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest stored entry of each query (chunked GEMM, float64 check of the best 8)."""
    qn = (queries.astype(np.float64) ** 2).sum(1)
    step = max(1, (256 << 20) // (4 * index.dim))
    best_d = np.full((len(queries), 0), np.inf)
    best_i = np.zeros((len(queries), 0), np.int64)
    for start in range(0, index.ntotal, step):
        x = index.vectors(start, start + step)
        d2 = (x ** 2).sum(1)[None, :] - 2.0 * (queries @ x.T) + qn[:, None]
        top = np.argsort(d2, axis=1)[:, :8]
        best_d = np.concatenate([best_d, np.take_along_axis(d2, top, 1)], axis=1)
        best_i = np.concatenate([best_i, top + start], axis=1)
        keep = np.argsort(best_d, axis=1)[:, :8]
        best_d = np.take_along_axis(best_d, keep, 1)
        best_i = np.take_along_axis(best_i, keep, 1)
    cand = np.stack([index.vectors(i, i + 1)[0] for i in best_i.ravel()])
    cand = cand.reshape(*best_i.shape, index.dim).astype(np.float64)
    dist = np.sqrt(((cand - queries[:, None, :]) ** 2).sum(-1))
    j = dist.argmin(1)
    rows = np.arange(len(queries))
    return best_i[rows, j], dist[rows, j]


def time_queries(index: SearchIndex, queries: np.ndarray, k: int, exact: bool,
                 count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Search one query at a time; return (latencies in ms, top-1 ids, top-1 distances)."""
    for q in queries[:2]:
        index.search(q[None], k, exact=exact)
    lat, ids, dists = [], [], []
    for q in queries[:count]:
        t0 = time.perf_counter()
        dist, idx = index.search(q[None], k, exact=exact)
        lat.append((time.perf_counter() - t0) * 1e3)
        ids.append(idx[0, 0])
        dists.append(dist[0, 0])
    return np.array(lat), np.array(ids), np.array(dists)


def run_config(n: int, dim: int, args: argparse.Namespace) -> list[dict]:
    """Benchmark one (size, dim) pair; return one result row per method."""
    storage = args.storage
    if storage == 'auto':
        storage = 'float16' if n * dim * 4 / 2 ** 30 > args.max_f32_gib else 'float32'
    t0 = time.perf_counter()
    index = build_index(n, dim, storage, args)
    build_s = time.perf_counter() - t0
    queries, src = make_queries(n, dim, args)
    gt_ids, gt_dist = exact_top1(index, queries)
    rows = []
    for method, exact, count in (('flat', True, args.flat_queries),
                                 ('approx', False, args.queries)):
        lat, ids, dists = time_queries(index, queries, args.k, exact, count)
        agree = (ids == gt_ids[:count]) | (np.abs(dists - gt_dist[:count])
                                           <= 1e-5 * gt_dist[:count])
        rows.append({'n': n, 'dim': dim, 'method': method, 'storage': storage,
                     'p50': np.percentile(lat, 50), 'p95': np.percentile(lat, 95),
                     'timed': count, 'agree': agree.mean(),
                     'build_s': build_s if method == 'approx' else float('nan'),
                     'cells': index.cells if method == 'approx' else 0,
                     'self_hit': (gt_ids == src).mean()})
    del index
    gc.collect()
    return rows


def markdown(rows: list[dict], args: argparse.Namespace) -> str:
    """Format result rows as a Markdown table with a header line of settings."""
    head = (f'threads={args.threads}, k={args.k}, rerank={args.rerank}, '
            f'projection={args.projection}, reduce_dim={args.reduce_dim}, '
            f'nprobe={args.nprobe}, '
            f'entries/place={args.entries_per_place}, noise entry/query='
            f'{args.entry_noise}/{args.query_noise}, queries={args.queries}, '
            f'faiss {faiss.__version__}')
    lines = [head, '',
             '| entries | dim | method | storage | p50 ms | p95 ms | timed queries | '
             'top-1 agreement with exact | build s | IVF cells | exact top-1 = source entry |',
             '|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|']
    for r in rows:
        build = '' if np.isnan(r['build_s']) else f'{r["build_s"]:.1f}'
        agree = '(reference)' if r['method'] == 'flat' else f'{100 * r["agree"]:.1f}%'
        lines.append(
            f'| {r["n"]} | {r["dim"]} | {r["method"]} | {r["storage"]} | {r["p50"]:.2f} | '
            f'{r["p95"]:.2f} | {r["timed"]} | {agree} | {build} | {r["cells"] or ""} | '
            f'{100 * r["self_hit"]:.1f}% |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Run every configuration and print the table."""
    args = parse_args(argv)
    bad = [d for d in args.dims if d % 4 or d <= 0]
    if bad:
        print(f'error: --dims must be positive multiples of 4, got {bad}', file=sys.stderr)
        return 2
    faiss.omp_set_num_threads(args.threads)
    rows = []
    for dim in args.dims:
        for n in args.sizes:
            rows.extend(run_config(n, dim, args))
            print('\n'.join(markdown(rows[-2:], args).splitlines()[-2:]), flush=True)
    table = markdown(rows, args)
    print(table)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
