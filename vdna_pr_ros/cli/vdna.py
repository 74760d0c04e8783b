"""``vdna-pr-vdna``: compute window VDNAs of a bag or image folder, save them, print a summary."""

from __future__ import annotations

import argparse
import sys

import torch

from vdna_pr_ros.cli.common import (add_config_options, add_source_options, config_from_args,
                                    required_source, run_main)
from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.features.windows import iter_windows, window_frame_ids
from vdna_pr_ros.pipeline.traverse import (calibration_for, load_backbone, require_window,
                                           traverse_features)
from vdna_pr_ros.vdna.distances import emd
from vdna_pr_ros.vdna.store import VdnaSet


def parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(prog='vdna-pr-vdna', description=__doc__)
    add_config_options(p)
    add_source_options(p, 'images', 'input')
    p.add_argument('--out', help='VDNA file to write (.pt)')
    p.add_argument('--calibration-out', help='also write the calibration used here')
    p.add_argument('--cache-dir', help='reuse/write per-frame feature caches here')
    return p


def command(args: argparse.Namespace) -> int:
    """Calibrate (or load a calibration), compute every window's VDNA, summarise."""
    cfg = config_from_args(args)
    spec = required_source(args, 'images', 'a bag or image folder')
    require_window(spec, cfg.vdna.seq_len, 'images source')
    backbone = load_backbone(cfg)
    calib = calibration_for(cfg, backbone, spec)
    if args.calibration_out:
        calib.save(args.calibration_out)
    feats = traverse_features(spec, FrameEncoder(backbone, calib, needs={'counts'}),
                              cfg.backbone.batch_size, args.cache_dir)
    seq_len = cfg.vdna.seq_len
    counts = torch.cat([b.counts for b in iter_windows(feats, seq_len)])
    names = [feats.names[i] for i in window_frame_ids(len(feats), seq_len)]
    vdnas = VdnaSet(counts, seq_len, calib.meta(), names)
    hist = vdnas.histograms()
    step = emd(hist[1:], hist[:-1]) if len(hist) > 1 else torch.zeros(1)
    print(f'backbone {backbone.backbone_id}: {len(backbone.layer_names)} layers, '
          f'{calib.n_neurons} neurons; calibration {calib.calibration_id} ({calib.bins} bins)')
    print(f'{len(feats)} frames -> {len(vdnas.names)} windows of L={seq_len}; VDNA '
          f'{calib.n_neurons} x {calib.bins}; {feats.meta.get("source_summary", "")}')
    print(f'EMD between consecutive windows: mean {step.mean():.4f}, max {step.max():.4f}')
    if args.out:
        vdnas.save(args.out)
        print(f'wrote {args.out}')
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    return run_main(parser, command, argv)


if __name__ == '__main__':
    sys.exit(main())
