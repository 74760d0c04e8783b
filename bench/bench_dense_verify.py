"""
Measure dense verification (verification.dense) against ORB on true and far frame pairs.

Per dataset, ``--pairs`` query frames drawn with a fixed seed; each is paired with the map frame
of its own place (true pair) and with a map frame at least 10 frames away (far pair):

- Corridor: ``query`` i vs ``ref`` i (160x120);
- Gardens Point day: ``day_left`` i vs ``day_right`` i (960x540; evaluation only: nothing here
  was tuned on it);
- Gardens Point low-light: :func:`vdna_pr_ros.evaluation.lowlight.low_light` of ``day_left`` i
  (seed 1000 + i) vs ``day_right`` i;
- Nordland validation: ``winter`` vs ``summer``, frames after ``images-19040.png`` (64x32; each
  frame 10 s from the next, so 10 frames apart are different places).

Reported per verifier: the fraction of true pairs verified and of far pairs wrongly verified,
the median inliers of true pairs and the most inliers of a far pair. Verifiers: ORB with the
defaults; ORB, and SIFT as RootSIFT, with the opt-in image-side help (CLAHE, frames
upsampled to 480 px on the shorter side); dense with the defaults (fundamental matrix,
min_inliers 83, chosen on Nordland training frames); dense with a homography and min_inliers
140 (chosen on Corridor: above its far pairs, so Corridor's row is in-sample). The
dense maps are MobileNetV2 ``expanded_conv_12/expand`` (14x14, in the pipeline's default layer
list) refined on ``expanded_conv_6/expand`` (28x28). Cost: per pair of dense verification
(matching, refinement, RANSAC) and per frame for making its dense features from the maps; the
backbone pass is not counted (the pipeline runs it anyway).

Usage: python bench/bench_dense_verify.py [--shared ../shared] [--pairs 100]
       [--out bench/results/dense_verify.md]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
import sys
import time

from _common import load_average, passive_openmp, SHARED, write_result

# one BLAS thread: a 196 x 576 x 196 product takes 0.8 ms on one, 5-17 ms spread over two
# busy cores
passive_openmp(blas_threads='1')

import numpy as np  # noqa: E402

from vdna_pr_ros.backbones import build_backbone  # noqa: E402
from vdna_pr_ros.config import BackboneConfig, VerifyConfig  # noqa: E402
from vdna_pr_ros.evaluation.lowlight import low_light  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.verification import (  # noqa: E402
    dense_evidence, dense_features_batch, DenseParams, FeatureExtractor, GeometryParams,
    verify_pair)

COARSE, FINE = 'expanded_conv_12/expand', 'expanded_conv_6/expand'
FAR = 10
VERIFIERS = {
    'dense (default: fundamental, min_inliers 83, chosen on Nordland train)': DenseParams(),
    'dense (homography, min_inliers 140, chosen on Corridor)':
        DenseParams(model='homography', min_inliers=140),
}
ORB_HELP = VerifyConfig(clahe=True, upsample_to=480)
SIFT_HELP = VerifyConfig(features='sift', clahe=True, upsample_to=480, rootsift=True)


def datasets(shared: Path) -> dict:
    """Name -> (query loader, map loader, number of frames, true map index of a query)."""
    data = shared / 'data'
    cor, gp = data / 'corridor', data / 'gardens_point'
    nord = data / 'nordland_64x32'
    val = list(range(19050, 23841, 10))
    gt = {}
    with open(cor / 'ground_truth.csv') as f:
        for row in csv.DictReader(f):
            gt.setdefault(int(row['query_index']), []).append(int(row['map_index']))
    return {
        'Corridor (160x120)': (lambda i: read_image_file(cor / 'query' / f'{i:07d}.jpg'),
                               lambda j: read_image_file(cor / 'ref' / f'{j:07d}.jpg'),
                               111, lambda i: i if i in gt.get(i, [i]) else gt[i][0]),
        'Gardens Point day (960x540)': (
            lambda i: read_image_file(gp / 'day_left' / f'Image{i:03d}.jpg'),
            lambda j: read_image_file(gp / 'day_right' / f'Image{j:03d}.jpg'), 200, int),
        'Gardens Point low-light transform': (
            lambda i: low_light(read_image_file(gp / 'day_left' / f'Image{i:03d}.jpg'),
                                1000 + i),
            lambda j: read_image_file(gp / 'day_right' / f'Image{j:03d}.jpg'), 200, int),
        'Nordland val (64x32)': (
            lambda i: read_image_file(nord / 'winter' / f'images-{val[i]:05d}.png'),
            lambda j: read_image_file(nord / 'summer' / f'images-{val[j]:05d}.png'),
            len(val), int),
    }


def sample_pairs(n: int, count: int, true_of, rng) -> tuple[list, list]:
    """``count`` true pairs and as many far pairs (>= FAR frames apart) of n frames."""
    queries = rng.choice(n, min(count, n), replace=False)
    far = []
    for i in queries:
        j = int(rng.integers(0, n - 2 * FAR + 1))
        far.append((int(i), int((i + FAR + j) % n)))
    return [(int(i), true_of(int(i))) for i in queries], far


def main() -> int:
    """Run the measurement and write a Markdown table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--pairs', type=int, default=100)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default='')
    args = p.parse_args()
    shared = Path(args.shared)
    backbone = build_backbone(BackboneConfig(
        kind='onnx', weights=str(shared / 'models' / 'mobilenet_v2_1.0_224.onnx'),
        layers=[COARSE, FINE], threads=1))
    orb = FeatureExtractor.from_config(VerifyConfig())
    helped = FeatureExtractor.from_config(ORB_HELP)
    sift = FeatureExtractor.from_config(SIFT_HELP)
    orb_params = GeometryParams.from_config(VerifyConfig(), orb.norm)
    sift_params = GeometryParams.from_config(SIFT_HELP, sift.norm)
    rows, make_ms, pair_ms = [], [], []
    rng = np.random.default_rng(args.seed)
    for name, (load_q, load_m, n, true_of) in datasets(shared).items():
        true_pairs, far_pairs = sample_pairs(n, args.pairs, true_of, rng)
        frames = {}
        for side, load, idx in (('q', load_q, {i for i, _ in true_pairs + far_pairs}),
                                ('m', load_m, {j for _, j in true_pairs + far_pairs})):
            for k in sorted(idx):
                frames[side, k] = load(k)
        keys = sorted(frames)
        dense = {}
        for b in range(0, len(keys), 16):
            batch = keys[b:b + 16]
            imgs = [frames[k] for k in batch]
            coarse, fine = backbone.forward(imgs)
            t0 = time.perf_counter()
            feats = dense_features_batch(coarse, [(im.shape[1], im.shape[0]) for im in imgs],
                                         fine)
            make_ms.append((time.perf_counter() - t0) * 1e3 / len(batch))
            dense.update(zip(batch, feats))
        local = {k: orb.extract(im) for k, im in frames.items()}
        local_help = {k: helped.extract(im) for k, im in frames.items()}
        local_sift = {k: sift.extract(im) for k, im in frames.items()}
        print(f'{name}: {len(frames)} frames described', flush=True)

        def local_row(label, feats, params=orb_params):
            res = [[verify_pair(feats['q', i], feats['m', j], params) for i, j in pairs]
                   for pairs in (true_pairs, far_pairs)]
            return row(name, label, res)
        rows.append(local_row('ORB (default)', local))
        rows.append(local_row('ORB + CLAHE + upsample to 480', local_help))
        rows.append(local_row('RootSIFT + CLAHE + upsample to 480', local_sift, sift_params))
        for label, params in VERIFIERS.items():
            res = []
            for pairs in (true_pairs, far_pairs):
                out = []
                for i, j in pairs:
                    ev = dense_evidence(dense['q', i], dense['m', j], params)
                    pair_ms.append(ev.time_ms)
                    out.append(ev)
                res.append(out)
            rows.append(row(name, label, res))
    table = ('| dataset | verifier | true pairs verified | far pairs wrongly verified | '
             'inliers true (median) | inliers far (max) |\n'
             '|---|---|---:|---:|---:|---:|\n' + '\n'.join(rows))
    cost = (f'\nDense cost on this machine (load average {load_average()}): verification '
            f'{np.median(pair_ms):.2f} / {np.percentile(pair_ms, 95):.2f} ms per pair '
            f'(p50 / p95, {len(pair_ms)} pairs); dense features from the two maps '
            f'{np.median(make_ms):.2f} ms per frame (median over batches of 16). '
            f'{args.pairs} true and {args.pairs} far pairs per dataset, seed {args.seed}; '
            f'far = at least {FAR} frames apart.\n\n'
            'Thresholds: the dense default (fundamental matrix, 83 inliers) was chosen on '
            'Nordland training frames (winter vs summer, up to images-19040: above the 99.5th '
            'percentile of 800 pairs >= 2 minutes apart); the homography row (140) on '
            'Corridor (above the most inliers of 800 of its pairs >= 10 frames apart), so its '
            'Corridor row is in-sample. Nothing was tuned on Gardens Point; the parameters of '
            'the low-light transform were set by looking at its output. Inlier threshold: '
            'half a 28x28 cell in pixels of the query image. One BLAS thread.\n\n'
            'Command: `python bench/bench_dense_verify.py --out bench/results/dense_verify.md`\n')
    print(table + '\n' + cost)
    if args.out:
        write_result(args.out, '# Dense verification vs ORB on true and far pairs\n\n'
                     + table + '\n' + cost)
    return 0


def row(dataset: str, label: str, res: list) -> str:
    """One table row from the results on true pairs and on far pairs."""
    true, far = res
    inl_t = [r.inliers for r in true]
    inl_f = [r.inliers for r in far]
    not_ver = sum(r.status == 'not_verifiable' for r in true)
    note = f' ({not_ver} not verifiable)' if not_ver else ''
    return (f'| {dataset} | {label} | {np.mean([r.status == "verified" for r in true]):.1%}'
            f'{note} | {np.mean([r.status == "verified" for r in far]):.1%} | '
            f'{np.median(inl_t):.0f} | {max(inl_f):.0f} |')


if __name__ == '__main__':
    sys.exit(main())
