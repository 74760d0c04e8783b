"""
Look-alike test of geometric verification: queries from another place must never verify.

Queries are Nordland winter frames (railway footage, ../shared/data/nordland_64x32) against
every frame of the Gardens Point day_right map (a campus walk): each query is verified with
the node's default ``verify`` settings against all 200 map frames, a stricter test than the
node's top 5. Nordland frames are 64x32: as they are they are reported "not verifiable";
upscaled (``--upscale``, bicubic) they yield blurry ORB features, and are then verified. No
pair may pass. The same is reported for Gardens Point day_left frames against the map
(the same route): pairs near the query's own place should verify, and pairs more than
``--far`` frames away are look-alikes of the same campus that should not.

The second table tests whole wrong hypotheses the way the node verifies them: every
day_left query window (L = 5) with a full sequence behind it (D = 25) is given candidates
``--offsets`` frames from its place (either side, each at the slowest, unit and fastest
matching speed), verified with the newest pair only, the window's pairs, or every claimed
pair (the default, up to D + L - 1 = 29). Far-away candidates must never verify; near misses
show how far the fundamental-matrix test reaches along a route (it checks that two views
overlap, not that they are within the ground truth's +-2 frames).

The third table tests the cascade's dense stage (``verify.dense``: frames too small for ORB,
verified on the backbone's first-layer grid), one pair at a time, the stage's weakest use:
Nordland winter 64x32 against the day_right frames shrunk to 64x32, and day_left shrunk the
same way against them (pairs more than ``--far`` frames away must not verify). In the node the
stage only corroborates the ratio fallback (``vdna_pr_ros.matching.decision``).

Usage: python bench/bench_lookalike.py [--shared ../shared] [--queries 20] [--upscale 10]
       [--offsets 3 6 12 25 50] [--out bench/results/lookalike.md]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from _common import load_average, mobilenet, SHARED, write_result
import cv2
import numpy as np


from vdna_pr_ros.config import MatchingConfig, VerifyConfig  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.verification import (  # noqa: E402
    path_frames, QueryFrames, status_counts, Verifier)
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer  # noqa: E402

SEQ_LEN = 5
#: The dense stage's test frames: Nordland's size.
TINY = (64, 32)


def run(verifier: Verifier, queries: list[np.ndarray], maps: dict, places=None,
        far: int = 10) -> tuple:
    """Verify every query against every map frame: statuses, pairs, most inliers/matches."""
    counts: dict[str, int] = {}
    best = most = 0
    for q, rgb in enumerate(queries):
        results = verifier.verify_newest(verifier.extractor.extract(rgb), list(maps), maps.get,
                                         budget_ms=0)
        if places is not None:
            away = sum(r.verified and abs(j - places[q]) > far
                       for j, r in zip(maps, results))
            counts['verified_far'] = counts.get('verified_far', 0) + int(away)
        for status, n in status_counts(results).items():
            counts[status] = counts.get(status, 0) + n
        best = max([best] + [r.inliers for r in results])
        most = max([most] + [r.matches for r in results])
    return counts, len(queries) * len(maps), best, most


def dense_table(shared: Path, queries: dict, far: int) -> str:
    """Rows of the dense stage's look-alike test: 64x32 queries vs day_right at 64x32."""
    backbone = mobilenet(shared.parent)
    cfg = resolve_layer(dataclass_copy(VerifyConfig(), top_k=10**6, dense_top_k=10**6,
                                       stop_at_verified=False),
                        backbone.layer_names)
    verifier = Verifier(cfg)
    describer = DenseDescriber.from_config(cfg, backbone.layer_names, backbone)

    def describe(rgb: np.ndarray):
        tiny = cv2.resize(rgb, TINY, interpolation=cv2.INTER_AREA)
        return describer.join(verifier.extractor, verifier.extractor.extract(tiny), tiny)
    gp = shared / 'gardens_point'
    maps = {j: describe(read_image_file(gp / 'day_right' / f'Image{j:03d}.jpg'))
            for j in range(200)}
    rows = []
    for label, (images, where) in queries.items():
        counts: dict[str, int] = {}
        best = most = 0
        for q, rgb in enumerate(images):
            results = verifier.verify_newest(describe(rgb), list(maps), maps.get, budget_ms=0)
            for status, n in status_counts(results).items():
                counts[status] = counts.get(status, 0) + n
            if where is not None:
                away = sum(r.verified and abs(j - where[q]) > far
                           for j, r in zip(maps, results))
                counts['verified_far'] = counts.get('verified_far', 0) + int(away)
            best = max([best] + [r.inliers for r in results])
            most = max([most] + [r.matches for r in results])
        rows.append(f'| {label} | {len(images)} | {len(images) * len(maps)} | '
                    f'{counts.get("verified", 0)} | {most} | {best} | {counts} |')
    # a pair with fewer tentative matches than the inliers it needs is not fitted (0 inliers)
    return ('| queries vs the 200 day_right frames at 64x32, dense stage, one pair | '
            'queries | pairs | verified pairs | most matches | most inliers (pairs fitted) | '
            'statuses |\n|---|---:|---:|---:|---:|---:|---|\n' + '\n'.join(rows)
            + f'\n\ndense stage: {cfg.dense_layer}, {cfg.dense_min_inliers_coarse} inliers '
            f'(a pair with fewer tentative matches is not fitted), spread {cfg.dense_min_spread}')


def wrong_hypotheses(cfg: VerifyConfig, queries: list, maps: dict, offsets: list[int],
                     depth: int, pairs: int) -> dict[int, tuple[int, int]]:
    """Verify off-place candidates of full-sequence windows: {|offset|: (tried, verified)}."""
    matching = MatchingConfig()
    speeds = sorted({matching.speed_min, 1.0, matching.speed_max})
    span = depth + SEQ_LEN - 1
    verifier = Verifier(dataclass_copy(cfg, window_pairs=pairs))
    out: dict[int, list[int]] = {abs(o): [0, 0] for o in offsets}
    for newest in range(span - 1, len(queries)):
        query = QueryFrames.from_features([(newest - k, queries[newest - k])
                                           for k in range(span)])
        for offset in offsets:
            for speed in speeds:
                entry = newest + offset
                if not span <= entry < len(maps):
                    continue
                claimed = [(w - j, maps.get(w - j)) for w, j in
                           path_frames(entry, speed, SEQ_LEN, depth)]
                result = verifier.verify(query, [entry], lambda _, n: claimed[:n],
                                         budget_ms=0)[0]
                out[abs(offset)][0] += 1
                out[abs(offset)][1] += int(result.verified)
    return {k: (v[0], v[1]) for k, v in out.items()}


def hypothesis_table(cfg: VerifyConfig, queries: list, maps: dict, offsets: list[int]) -> str:
    """One row per pair rule: the share of off-place candidates verified, per distance."""
    depth = MatchingConfig().sequence_length
    rows = []
    for label, pairs in (('newest frames only (1)', 1), (f'window ({SEQ_LEN})', SEQ_LEN),
                         (f'every claimed pair (0: up to {depth + SEQ_LEN - 1}), default', 0)):
        found = wrong_hypotheses(cfg, queries, maps, offsets, depth, pairs)
        cells = ' | '.join(f'{100 * v / t:.1f} % of {t}' for t, v in
                           (found[k] for k in sorted(found)))
        rows.append(f'| {label} | {cells} |')
    dist = sorted({abs(o) for o in offsets})
    return ('| pairs tried (verify.window_pairs) | '
            + ' | '.join(f'{d} frames off' for d in dist) + ' |\n|---|'
            + '---:|' * len(dist) + '\n' + '\n'.join(rows))


def main() -> int:
    """Run the look-alike test and write a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--queries', type=int, default=20)
    p.add_argument('--upscale', type=int, default=10)
    p.add_argument('--far', type=int, default=10)
    p.add_argument('--offsets', type=int, nargs='+', default=[3, 6, 12, 25, 50])
    p.add_argument('--out', default='')
    args = p.parse_args()
    shared = Path(args.shared) / 'data'
    cfg = VerifyConfig()
    verifier = Verifier(dataclass_copy(cfg, top_k=10**6, stop_at_verified=False))
    gp = shared / 'gardens_point'
    maps = {j: verifier.extractor.extract(read_image_file(gp / 'day_right' / f'Image{j:03d}.jpg'))
            for j in range(200)}
    names = sorted((shared / 'nordland_64x32' / 'winter').glob('*.png'))
    # validation part of Nordland (after images-19040.png), spread evenly
    names = [n for n in names if n.name > 'images-19040.png']
    picks = [names[i] for i in np.linspace(0, len(names) - 1, args.queries).astype(int)]
    small = [read_image_file(n) for n in picks]
    big = [cv2.resize(im, (im.shape[1] * args.upscale, im.shape[0] * args.upscale),
                      interpolation=cv2.INTER_CUBIC) for im in small]
    places = np.linspace(0, 199, args.queries).astype(int)
    same = [read_image_file(gp / 'day_left' / f'Image{i:03d}.jpg') for i in places]
    rows = []
    for label, queries, where in (
            ('Nordland winter 64x32, as they are', small, None),
            (f'Nordland winter upscaled x{args.upscale} (bicubic)', big, None),
            (f'Gardens Point day_left (same route; verified_far: > {args.far} frames away)',
             same, places)):
        counts, pairs, best, most = run(verifier, queries, maps, where, args.far)
        rows.append(f'| {label} | {len(queries)} | {pairs} | {counts.get("verified", 0)} | '
                    f'{most} | {best} | {counts} |')
    day_left = [verifier.extractor.extract(read_image_file(gp / 'day_left' / f'Image{i:03d}.jpg'))
                for i in range(200)]
    offsets = sorted({o * sign for o in args.offsets for sign in (-1, 1)})
    hypotheses = hypothesis_table(cfg, day_left, maps, offsets)
    dense = dense_table(shared, {
        'Nordland winter 64x32 (another place)': (small, None),
        f'Gardens Point day_left at 64x32 (verified_far: > {args.far} frames away)':
            (same, places)}, args.far)
    load = load_average()
    table = ('| queries vs the 200 Gardens Point day_right frames | queries | pairs | '
             'verified pairs | most matches | most inliers | statuses |\n'
             '|---|---:|---:|---:|---:|---:|---|\n'
             + '\n'.join(rows)
             + '\n\nOff-place candidates of every day_left window with a full sequence (D = '
             f'{MatchingConfig().sequence_length}, L = {SEQ_LEN}) at speeds 0.8 / 1 / 1.25, '
             'verified:\n\n' + hypotheses + '\n\n' + dense
             + f'\n\nmin_inliers {cfg.min_inliers}, {cfg.max_features} '
             f'{cfg.features.upper()} features; load average {load}')
    print(table)
    if args.out:
        write_result(args.out, table)
    return 0


def dataclass_copy(cfg: VerifyConfig, **changes) -> VerifyConfig:
    """Return ``cfg`` with ``changes``."""
    import dataclasses
    return dataclasses.replace(cfg, **changes)


if __name__ == '__main__':
    sys.exit(main())
