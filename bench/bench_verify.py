"""
Benchmark geometric verification: time to verify a query's top 5 candidates at 1000 ORB features.

With the shared Gardens Point folders: the day_left frames are queries, the day_right frames
the map (one entry per frame, windows of L = 5); each query window is verified against the five
map entries around its own place (the candidates a correct ranking would give, i.e. the
hardest, most-matching case), as :class:`vdna_pr_ros.verification.Verifier` does in the node.
Rows from one run, all with a full sequence behind each query (D = 25, speed 1): ``newest``
pairs only (``verify.window_pairs`` 1), the ``window``'s L pairs (5), and the default
``sequence``, every claimed pair (up to D + L - 1 = 29), stopping at the first verified. These
three are ``cold``: each query is verified with an empty pair memo (a candidate seen for the
first time, the costliest case). The ``sequence, streamed`` row verifies every consecutive
window in stream order with the memo kept, as the node does. Reported per query: feature
extraction of one frame (the node describes each frame once), verification of the 5
candidates (matching + RANSAC) in wall and CPU time, p50/p95, and the candidates verified,
with the machine's load average. Images are detected at
``verify.max_side`` (640 px).

Usage: python bench/bench_verify.py [--shared ../shared] [--queries 60] [--features 1000]
       [--out bench/results/verify.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
import time

from _common import load_average, SHARED, write_result
import numpy as np


from vdna_pr_ros.config import MatchingConfig, VerifyConfig  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.verification import path_frames, QueryFrames, Verifier  # noqa: E402

SEQ_LEN = 5
DEPTH = MatchingConfig().sequence_length
SPAN = DEPTH + SEQ_LEN - 1


def main() -> int:
    """Run the benchmark and write a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--queries', type=int, default=60)
    p.add_argument('--features', type=int, default=1000)
    p.add_argument('--kind', default='orb')
    p.add_argument('--out', default='')
    args = p.parse_args()
    gp = Path(args.shared) / 'data' / 'gardens_point'
    extractor = Verifier(VerifyConfig(features=args.kind, max_features=args.features)).extractor
    frames = range(200)
    query_f, extract_ms = {}, []
    for i in frames:
        rgb = read_image_file(gp / 'day_left' / f'Image{i:03d}.jpg')
        t0 = time.perf_counter()
        query_f[i] = extractor.extract(rgb)
        extract_ms.append((time.perf_counter() - t0) * 1e3)
    map_f = {j: extractor.extract(read_image_file(gp / 'day_right' / f'Image{j:03d}.jpg'))
             for j in frames}
    step = max(1, (198 - SPAN) // args.queries)
    ids = list(range(SPAN, 198, step))[:args.queries]
    rows = []
    for mode, pairs, stream in (('newest, cold', 1, False), ('window, cold', SEQ_LEN, False),
                                ('sequence, cold', 0, False),
                                ('sequence, streamed', 0, True)):
        verifier = Verifier(VerifyConfig(features=args.kind, max_features=args.features,
                                         window_pairs=pairs))
        queries = list(range(SPAN, 198)) if stream else ids
        rows.append(run(mode, verifier, queries, query_f, map_f, extract_ms, args, stream))
    table = ('| pairs | features | max | keypoints/query | queries | extract ms p50 / p95 | '
             'verify top 5 ms p50 / p95 (wall) | verify top 5 CPU ms p50 / p95 | '
             'verified candidates | load average 1/5/15 min |\n'
             '|---|---|---:|---:|---:|---:|---:|---:|---:|---|\n' + '\n'.join(rows))
    print(table)
    if args.out:
        write_result(args.out, table)
    return 0


def run(mode: str, verifier: Verifier, ids: list[int], query_f: dict, map_f: dict,
        extract_ms: list[float], args, stream: bool) -> str:
    """Verify every query's five candidates around its place; return a table row."""
    def pairs_of(entry: int, n: int) -> list:
        return [(w - j, map_f.get(w - j)) for w, j in path_frames(entry, 1.0, SEQ_LEN, DEPTH, n)]

    def window(i: int) -> QueryFrames:
        return QueryFrames.from_features([(i - k, query_f[i - k]) for k in range(SPAN)])
    verifier.verify(window(ids[0]), [ids[0]], pairs_of, budget_ms=0)  # compile the kernel
    verify_ms, cpu_ms, verified = [], [], 0
    for i in ids:
        if not stream:
            verifier.memo.clear()
        t1, c1 = time.perf_counter(), time.process_time()
        results = verifier.verify(window(i), list(range(i - 2, i + 3)), pairs_of, budget_ms=0)
        verify_ms.append((time.perf_counter() - t1) * 1e3)
        cpu_ms.append((time.process_time() - c1) * 1e3)
        verified += sum(r.verified for r in results)
    load = load_average()
    keypoints = np.mean([len(query_f[i]) for i in ids])
    return (f'| {mode} | {args.kind} | {args.features} | {keypoints:.0f} | {len(ids)} | '
            f'{np.median(extract_ms):.1f} / {np.percentile(extract_ms, 95):.1f} | '
            f'{np.median(verify_ms):.1f} / {np.percentile(verify_ms, 95):.1f} | '
            f'{np.median(cpu_ms):.1f} / {np.percentile(cpu_ms, 95):.1f} | '
            f'{verified}/{5 * len(ids)} | {load} |')


if __name__ == '__main__':
    sys.exit(main())
