"""
Nordland validation recall of an encoder vs the quantile code, from the training caches.

Reads the per-frame caches ``vdna-pr-train`` built (``runs/cache``: 100 bins, the training
calibration), takes the frames after ``--split`` of summer (map) and winter (queries), and
scores single windows of L = 5 (+-1 frame) with all neurons: the 4-quantile code, E's codes,
both again after per-traverse standardisation of every descriptor dimension (a stand-in for a
domain-normalisation stage), and exact EMD over ``--emd-neurons`` fixed random neurons.

Usage: python bench/eval_encoder_cache.py encoders/mnv2_nordland_v1.pt [--cache-dir runs/cache]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np
import torch


from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint  # noqa: E402
from vdna_pr_ros.encoder.model import code_descriptor  # noqa: E402
from vdna_pr_ros.features.frames import TraverseFeatures  # noqa: E402
from vdna_pr_ros.training.data import split_at_name  # noqa: E402
from vdna_pr_ros.training.windows import make_windows  # noqa: E402
from vdna_pr_ros.vdna.histogram import normalise  # noqa: E402
from vdna_pr_ros.vdna.quantiles import quantile_codes_from_counts  # noqa: E402


def _recall(db: torch.Tensor, queries: torch.Tensor, p: float = 2.0) -> tuple[float, float]:
    """R@1 and R@5 (in %) with frame-aligned traverses, positives within 1 frame."""
    idx = torch.topk(torch.cdist(queries, db, p=p), 5, largest=False).indices.numpy()
    hit = np.abs(idx - np.arange(len(queries))[:, None]) <= 1
    return 100 * hit[:, 0].mean(), 100 * hit.any(axis=1).mean()


def _standardise(x: torch.Tensor) -> torch.Tensor:
    return (x - x.mean(0)) / (x.std(0) + 1e-6)


def main(argv: list[str] | None = None) -> int:
    """Print a markdown table of R@1 / R@5."""
    p = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    p.add_argument('checkpoint')
    p.add_argument('--cache-dir', default='runs/cache')
    p.add_argument('--split', default='images-19040.png', help='last training frame')
    p.add_argument('--emd-neurons', type=int, default=1024, help='0: skip exact EMD')
    args = p.parse_args(argv)
    ckpt = EncoderCheckpoint.load(args.checkpoint)
    folders = {f.name.split('-')[0]: f for f in Path(args.cache_dir).iterdir() if f.is_dir()}
    feats = [TraverseFeatures.load(folders[s]) for s in ('summer', 'winter')]
    for f in feats:
        ckpt.check_compatible(f.meta, 'cache')
    val = make_windows([split_at_name(f, args.split)[1] for f in feats], 5)
    n = val.n_neurons
    desc = {'quantile code': [], 'E codes': []}
    for t in (0, 1):
        parts = {k: [] for k in desc}
        for _, counts in val.traverse_counts(t, None, chunk=16):
            parts['quantile code'].append(quantile_codes_from_counts(counts).flatten(1))
            parts['E codes'].append(code_descriptor(ckpt.encoder.encode(normalise(counts))))
        for k in desc:
            desc[k].append(torch.cat(parts[k]) / (np.sqrt(n) if k == 'quantile code' else 1))
    print(f'Nordland validation, {len(val) // 2} windows per season, all {n} neurons, '
          f'{val.bins} bins\n\n| descriptor | R@1 | R@5 | standardised R@1 | standardised R@5 |'
          '\n|---|---:|---:|---:|---:|')
    for name, (db, queries) in desc.items():
        raw, std = _recall(db, queries), _recall(_standardise(db), _standardise(queries))
        print(f'| {name} | {raw[0]:.1f} | {raw[1]:.1f} | {std[0]:.1f} | {std[1]:.1f} |')
    if args.emd_neurons:
        gen = torch.Generator().manual_seed(0)
        sel = torch.randperm(n, generator=gen)[:args.emd_neurons].sort().values
        # mean 1-D EMD over neurons = L1 distance between the concatenated CDFs
        cdf = [torch.cat([torch.cumsum(normalise(c), -1).flatten(1)
                          for _, c in val.traverse_counts(t, sel)]) for t in (0, 1)]
        r1, r5 = _recall(cdf[0], cdf[1], p=1.0)
        print(f'| exact EMD ({args.emd_neurons} random neurons) | {r1:.1f} | {r5:.1f} | | |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
