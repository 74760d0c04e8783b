#!/usr/bin/env python3
"""
Where the node's search time goes, and what the approximate index's settings trade for it.

The node's ``auto`` index on the benchmark map (the Gardens Point day_right map grown to
``--entries`` entries, as in ``bench/bench_node.py``), queried with the node's own normalised
day_left windows (captured from :class:`~vdna_pr_ros.pipeline.live.LivePipeline`). Each
timing evicts the caches first (a pass over 64 MB), because in the node the backbone has
just run and the index's memory is cold: the full faiss search, the projection alone, the
projection + inverted file, and the exact re-ranking rows read back. Then the same stored
vectors are indexed with other ``reduce_dim`` / ``rerank`` / ``nprobe`` settings and compared
with exact search (top-1 agreement, overlap of the 50 entries the sequence matcher receives).

Usage: python bench/profile_search.py [--shared ../shared] [--entries 10000] [--queries 160]
       [--workdir runs/profile_frame] [--out bench/results/profile_search.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
import sys
import time

import _common  # first: this checkout on sys.path, the environment

_common.passive_openmp()

from bench_node import benchmark_map, shared_inputs  # noqa: E402
import numpy as np  # noqa: E402

from vdna_pr_ros.config import Config  # noqa: E402
from vdna_pr_ros.maps.search import SearchIndex  # noqa: E402
from vdna_pr_ros.pipeline.live import LivePipeline  # noqa: E402
from vdna_pr_ros.ros import messages, replay  # noqa: E402

#: (reduce_dim, rerank, nprobe): the defaults first.
SETTINGS = ((128, 100, 32), (128, 50, 32), (64, 100, 32), (64, 50, 32), (32, 50, 32))
SHORTLIST = 50  # matching.shortlist: what the sequence matcher asks for
_JUNK = np.ones(64 << 20, np.uint8)


def node_queries(map_path: Path, left: Path, n: int) -> tuple[LivePipeline, np.ndarray]:
    """Run the node's pipeline (no verification) over day_left; return it and its queries."""
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, node=dataclasses.replace(cfg.node, map_path=str(map_path), pipeline_threads=1),
        verify=dataclasses.replace(cfg.verify, enabled=False))
    live = LivePipeline(cfg)
    live.warm_up()
    queries, search = [], live.map.search_arrays

    def recording(q, k, *args, **kwargs):
        queries.append(np.array(q, np.float32))
        return search(q, k, *args, **kwargs)
    live.map.search_arrays = recording
    bag = replay.read_bag_images(left)
    for i, msg in enumerate(bag.messages[:n + 4]):
        live.process(messages.image_to_rgb(msg, f'{left} #{i}', 10**8), 10**8 * i)
    return live, np.concatenate(queries)


def cold_ms(fn, queries: np.ndarray) -> float:
    """Median ms of ``fn(query)`` over the queries, each after evicting the caches."""
    times = []
    for q in queries:
        _JUNK.sum()
        start = time.perf_counter()
        fn(q[None])
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def stage_rows(index: SearchIndex, queries: np.ndarray) -> list[str]:
    """Cold timings of the node index's parts."""
    transform, ivf, _ = index._keep  # the trained faiss parts (see SearchIndex._build)
    ivf.nprobe = index.nprobe
    exact = index._exact

    def shortlist_rows(q):
        exact.reconstruct_batch(ivf.search(transform.apply(q), index.rerank)[1][0])
    full = cold_ms(lambda q: index.search(q, SHORTLIST), queries)
    proj = cold_ms(transform.apply, queries)
    probe = cold_ms(lambda q: ivf.search(transform.apply(q), index.rerank), queries)
    rows = cold_ms(shortlist_rows, queries)
    return [f'| whole search (k = {SHORTLIST}) | {full:.2f} |',
            f'| projection {index.dim} -> {index.reduce_dim} | {proj:.2f} |',
            f'| inverted file ({index.nprobe} of {index.cells} cells) | {probe - proj:.2f} |',
            f'| reading back the {index.rerank} shortlisted full vectors (a copy: an upper '
            f'bound of the re-ranking) | {rows - probe:.2f} |']


def setting_rows(vectors: np.ndarray, queries: np.ndarray, threshold: int) -> list[str]:
    """Agreement with exact search and cold latency for each of SETTINGS."""
    exact = SearchIndex(vectors.shape[1], kind='flat')
    exact.add(vectors)
    _, truth = exact.search(queries, SHORTLIST)
    rows = []
    for reduce_dim, rerank, nprobe in SETTINGS:
        index = SearchIndex(vectors.shape[1], kind='auto', auto_threshold=threshold,
                            reduce_dim=reduce_dim, rerank=rerank, nprobe=nprobe)
        index.add(vectors)
        _, found = index.search(queries, SHORTLIST)
        top1 = 100 * float(np.mean(found[:, 0] == truth[:, 0]))
        overlap = 100 * float(np.mean([len(set(a) & set(b)) / SHORTLIST
                                       for a, b in zip(found, truth)]))
        ms = cold_ms(lambda q: index.search(q, SHORTLIST), queries)
        rows.append(f'| {reduce_dim} | {rerank} | {nprobe} | {top1:.1f} | {overlap:.1f} | '
                    f'{ms:.2f} |')
    return rows


def main(argv: list[str] | None = None) -> int:
    """Profile the search and write the tables."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--shared', default=str(_common.SHARED))
    p.add_argument('--entries', type=int, default=10_000)
    p.add_argument('--queries', type=int, default=160)
    p.add_argument('--workdir', default='runs/profile_frame')
    p.add_argument('--out', default=str(_common.RESULTS / 'profile_search.md'))
    args = p.parse_args(argv)
    inputs = shared_inputs(Path(args.shared))
    if inputs is None:
        return 1
    model, right, left = inputs
    big = benchmark_map(Path(args.workdir), model, right, args.entries)
    live, queries = node_queries(big, left, args.queries)
    index = live.map._index()
    if not index.is_approximate:
        print(f'ERROR: the node index over {args.entries} entries is exact; use more entries',
              file=sys.stderr)
        return 1
    lines = [f'`python bench/profile_search.py --entries {args.entries} --queries '
             f"{len(queries)}`: the node's index ({index!r}), the node's normalised "
             f'day_left windows, caches evicted before each query, medians in ms, load '
             f'average {os.getloadavg()[0]:.1f}.', '', '| part | ms |', '|---|---:|',
             *stage_rows(index, queries), '',
             f'Other settings on the same {index.ntotal} vectors, against exact search:', '',
             '| reduce_dim | rerank | nprobe | top-1 = exact (%) | top-50 overlap (%) | '
             'search ms |', '|---:|---:|---:|---:|---:|---:|',
             *setting_rows(index.vectors(), queries, live.map.approx_above)]
    report = '\n'.join(lines)
    print(report)
    Path(args.out).write_text('# Search profile (bench/profile_search.py)\n\n' + report + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
