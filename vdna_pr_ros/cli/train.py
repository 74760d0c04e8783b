"""
``vdna-pr-train``: train the neuron encoder E (with head W) from a YAML config.

Runs the backbone once per traverse (cached per calibration), then trains E from the cached
per-frame histograms with triplet loss and hard-negative mining, validating every epoch.
Writes ``<out_dir>/best.pt`` (best validation Recall@1) and ``<out_dir>/last.pt`` (resumable).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path
import shutil
import sys
import time

from vdna_pr_ros.artefacts import atomic_path
from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.cli.common import check_outputs, run
from vdna_pr_ros.cli.schema_options import (
    add_schema_options, apply_schema_options, help_text, schema_options)
from vdna_pr_ros.config import Config, load_config
from vdna_pr_ros.config_fields import schema_field
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint
from vdna_pr_ros.encoder.shipped import inference_copy
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.io.sources import open_source
from vdna_pr_ros.training.contrastive import ContrastiveTrainer
from vdna_pr_ros.training.curve import plot_history
from vdna_pr_ros.training.data import calibrate_on, load_or_extract, split_at_name
from vdna_pr_ros.training.labels import make_labels
from vdna_pr_ros.training.trainer import check_train_config, Trainer
from vdna_pr_ros.training.windows import make_windows
from vdna_pr_ros.vdna.calibration import Calibration

LOG = logging.getLogger('vdna-pr-train')
#: The ``train`` fields a run overrides most (each overrides the config file).
OPTIONS = schema_options('train.split_after', 'train.out_dir', 'train.epochs',
                         'train.max_minutes', 'train.loss_on', 'train.seed', 'train.loss')


def parser() -> argparse.ArgumentParser:
    """Command-line options (each overrides the config file)."""
    p = argparse.ArgumentParser(prog='vdna-pr-train', description=__doc__.strip().splitlines()[0])
    p.add_argument('--config', required=True, help='YAML config (e.g. config/train_nordland.yaml)')
    # several values after one flag (not the generated comma list): paths may hold commas
    p.add_argument('--traverses', nargs='+', help=help_text(schema_field('train.traverses')))
    p.add_argument('--save', help='also copy the best checkpoint to this path')
    p.add_argument('--export', help='also write the best E alone (no W, no resume state) as an '
                   'inference artefact accepting any calibration of the same backbone and '
                   'layers (how encoders/ is made)')
    p.add_argument('--export-head', action='store_true',
                   help='keep W in the --export file (for the vdna-pr-w rows; not shipped)')
    add_schema_options(p, OPTIONS)
    p.add_argument('--resume', action='store_true', help='continue <out_dir>/last.pt')
    p.add_argument('--no-progress', action='store_true', help='no tqdm bars')
    p.add_argument('-v', '--verbose', action='store_true')
    return p


def _apply(cfg: Config, args: argparse.Namespace) -> Config:
    if args.traverses is not None:
        cfg.train.traverses = args.traverses
    apply_schema_options(args, cfg, OPTIONS)
    if len(cfg.train.traverses) < 2:
        raise ConfigError(f'train.traverses {cfg.train.traverses!r}: give at least two '
                          'traverses of the same route (e.g. Nordland summer and winter)')
    check_train_config(cfg.train)
    if cfg.train.gt != 'frames':
        raise ConfigError(f'train.gt {cfg.train.gt!r}: this tool supports frames (same index = '
                          'same place); metric ground truth needs poses in the caches')
    return cfg


def _train_frames(source: str, split_after: str) -> int | None:
    """Frames up to ``split_after`` in an image folder (None: all, or not a folder)."""
    files = getattr(open_source(source), 'files', None)
    if not split_after or files is None:
        return None
    names = [f.name for f in files]
    if split_after not in names:
        raise ConfigError(f'train.split_after {split_after!r} is not a file of {source!r}')
    return names.index(split_after) + 1


def _calibration(cfg: Config, backbone, out_dir: Path) -> Calibration:
    path = Path(cfg.vdna.calibration) if cfg.vdna.calibration else out_dir / 'calibration.pt'
    if path.exists():
        calib = Calibration.load(path)
        calib.check_backbone(backbone)
        if calib.bins != cfg.vdna.bins:
            raise ConfigError(f'calibration {str(path)!r} has {calib.bins} bins, the config '
                              f'asks for vdna.bins {cfg.vdna.bins}')
        return calib
    every = cfg.train.calibration_every
    limit = _train_frames(cfg.train.traverses[0], cfg.train.split_after)
    LOG.info('calibrating on every %d-th training frame of %s', every, cfg.train.traverses)
    calib = calibrate_on(backbone, cfg.train.traverses, cfg.vdna.bins, cfg.vdna.range_scale,
                         every_n=every, limit=None if limit is None else limit // every)
    calib.save(path)
    return calib


def command(args: argparse.Namespace) -> int:
    """Train as configured; 0 when training completed or stopped by plan, 1 on a NaN stop."""
    cfg = _apply(load_config(args.config), args)
    tc = cfg.train
    out_dir = Path(tc.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    backbone = build_backbone(cfg.backbone)
    calib = _calibration(cfg, backbone, out_dir)
    feats = [load_or_extract(backbone, calib, t, tc.cache_dir, cfg.backbone.batch_size,
                             not args.no_progress) for t in tc.traverses]
    t_feats = time.monotonic() - t0
    if tc.split_after:
        splits = [split_at_name(f, tc.split_after) for f in feats]
    else:
        cut = [int(len(f) * 0.8) for f in feats]
        splits = [split_at_name(f, f.names[c - 1]) for f, c in zip(feats, cut)]
    train = make_windows([s[0] for s in splits], cfg.vdna.seq_len)
    val = make_windows([s[1] for s in splits], cfg.vdna.seq_len)
    labels = make_labels(train, tc.pos_frames, tc.neg_frames)
    LOG.info('training windows: %s', labels.summary())
    data = {'traverses': [str(t) for t in tc.traverses], 'split_after': tc.split_after,
            'train_frames': [len(s[0]) for s in splits],
            'val_frames': [len(s[1]) for s in splits], 'seq_len': cfg.vdna.seq_len,
            'gt': f'frame index, positives within {tc.pos_frames}, negatives beyond '
                  f'{tc.neg_frames}', 'labels': labels.summary(),
            'backbone': dataclasses.asdict(cfg.backbone)}
    kind = ContrastiveTrainer if tc.loss == 'contrastive' else Trainer
    trainer = kind(train, labels, val, calib, cfg.encoder, tc, data, not args.no_progress)
    result = trainer.run(resume=args.resume)
    curve = plot_history(result.history, out_dir / 'curve.png')
    t_train = time.monotonic() - t0 - t_feats
    print(f'{result.stop_reason}; best validation {tc.select_by} R@1 {result.best_recall:.4f} '
          f'-> {result.best_path} (features {t_feats:.0f} s, training {t_train:.0f} s; '
          f'curve {curve})')
    for entry in result.history:
        print('  ' + ', '.join(f'{k} {v:.4f}' if isinstance(v, float) else f'{k} {v}'
                               for k, v in entry.items()))
    if args.save:
        with atomic_path(args.save) as tmp:
            shutil.copyfile(result.best_path, tmp)
        print(f'best checkpoint copied to {args.save}')
    if args.export:
        best = EncoderCheckpoint.load(result.best_path)
        inference_copy(best, keep_head=args.export_head).save(args.export)
        print(f'best E exported to {args.export}')
    if result.failed:
        print(f'ERROR: {result.stop_reason}', file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vdna-pr-train``."""
    args = parser().parse_args(argv)

    def checked() -> int:
        check_outputs(args)
        return command(args)
    return run(checked, args.verbose)


if __name__ == '__main__':
    sys.exit(main())
