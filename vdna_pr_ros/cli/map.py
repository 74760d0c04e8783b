"""
``vdna-pr-map``: replay a bag (or image folder) into a reference map file.

``--compact-dim D`` stores compact descriptors (PCA + whitening fitted on this traverse, see
``vdna_pr_ros.maps.compact``); ``--append MAP`` adds this traverse as a new session of an
existing map (its calibration and projection are reused, its settings checked).
"""

from __future__ import annotations

import argparse
import sys

from vdna_pr_ros.cli.common import (add_config_options, add_source_options, add_verify_options,
                                    config_from_args, required_source, run_main,
                                    verify_from_args)
from vdna_pr_ros.maps.build import build_map
from vdna_pr_ros.maps.compact import fit_projection
from vdna_pr_ros.maps.domain_stats import parse_normalisation
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_record import attach_statistics
from vdna_pr_ros.maps.merge import merge_maps
from vdna_pr_ros.pipeline.assembly import assemble
from vdna_pr_ros.pipeline.traverse import describe_traverse, require_window, scratch_dir
from vdna_pr_ros.verification import FeatureExtractor, intrinsics_from_config
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer
from vdna_pr_ros.verification.offline import attach_map_features


def parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(prog='vdna-pr-map', description=__doc__)
    add_config_options(p)
    add_source_options(p, 'map', 'reference traverse')
    add_verify_options(p)
    p.add_argument('--out', required=True, help='map file to write (.pt); written atomically')
    p.add_argument('--every-n-windows', type=int, help='keep every N-th window as an entry')
    p.add_argument('--cache-dir', help='reuse/write per-frame feature caches here')
    p.add_argument('--normalisation', help="store the entries' statistics for this domain "
                   'normalisation (none, center, standardise, whiten:<d>; default: the '
                   "matching section's, standardise)")
    p.add_argument('--compact-dim', type=int, help='store compact descriptors of this many '
                   'dims (PCA + whitening fitted on this traverse; capped by its rank)')
    p.add_argument('--whiten', type=float, help='whitening exponent of the compact '
                   'projection: 0 plain PCA .. 1 full whitening')
    p.add_argument('--append', help='existing map: write it plus this traverse as a new '
                   'session to --out (its calibration and projection are reused)')
    p.add_argument('--robot', default='', help='robot name stored with the new entries')
    p.add_argument('--session', default='', help='session name of the new entries '
                   '(default: the source path)')
    return p


def command(args: argparse.Namespace) -> int:
    """Build and save the map."""
    cfg = config_from_args(args)
    if args.normalisation:
        cfg.matching.normalisation = args.normalisation
    parse_normalisation(cfg.matching.normalisation)
    verify_from_args(args, cfg)
    spec = required_source(args, 'map', 'the bag or image folder to map')
    if args.compact_dim is not None:
        cfg.maps.compact_dim = args.compact_dim
    if args.whiten is not None:
        cfg.maps.compact_whiten = args.whiten
    base = MapDatabase.load(args.append) if args.append else None
    require_window(spec, cfg.vdna.seq_len, 'map source')
    domain = not cfg.vdna.calibration and base is None
    # an appended session bins like the map it joins (its calibration)
    parts = assemble(cfg, map_db=base, source=spec, needed_by='a map')
    method, encoder = parts.method, parts.encoder
    seq_len = cfg.vdna.seq_len
    # the window descriptors are spilled to the scratch folder and memory-mapped until the
    # map is saved: a map build holds one chunk of them at a time (memory/spill.py)
    with scratch_dir(None) as scratch:
        windows = describe_traverse(spec, encoder, method, seq_len, cfg.backbone.batch_size,
                                    scratch, args.cache_dir, fit=True, spill=True)
        notes = f'domain calibration on the map traverse {spec.path}' if domain else \
            f'calibration {cfg.vdna.calibration}'
        db = build_map(windows, method, parts.record(seq_len), seq_len,
                       args.every_n_windows or cfg.maps.every_n, notes, args.robot,
                       args.session or str(spec.path))
        summary = windows.meta.get('source_summary', '')
        del windows
        local = 'none'
        if cfg.verify.features != 'none':  # before merging: frame indices are this source's
            k = intrinsics_from_config(cfg.verify)
            names = parts.backbone.layer_names
            verify = resolve_layer(cfg.verify, names)
            count = attach_map_features(db, spec.open_frames(), FeatureExtractor.from_config(
                verify), list(k[:4]) if k else None,
                dense=DenseDescriber.from_config(verify, names, parts.backbone))
            local = f'{cfg.verify.features} for {count}/{len(db)} entries'
        db = _sessions(db, base, cfg, spec.path)
        attach_statistics(db, cfg.matching.normalisation)
        db.save(args.out)
    print(f'map {db.map_id}: {len(db)} entries, dim {db.dim}, L={seq_len}, method '
          f'{method.name}, poses {"yes" if db.has_poses else "no"}, local features {local}, '
          f'normalisation statistics {cfg.matching.normalisation}; {notes}')
    print(summary)
    print(f'wrote {args.out}')
    return 0


def _sessions(db: MapDatabase, base: MapDatabase | None, cfg, source: str) -> MapDatabase:
    """Make the new (labelled) session compact, and append it to ``base`` if given."""
    labelled = db
    if base is not None and base.projection is not None:
        labelled = labelled.with_projection(base.projection)  # the old map's projection
    elif base is None and cfg.maps.compact_dim > 0:
        proj = fit_projection(labelled.descriptors, cfg.maps.compact_dim, cfg.maps.compact_whiten)
        print(f'compact descriptors: {proj.in_dim} -> {proj.out_dim} dims (asked '
              f'{cfg.maps.compact_dim}; {len(labelled)} entries span at most '
              f'{len(labelled) - 1}), whitening {proj.whiten}')
        labelled = labelled.with_projection(proj)
    if base is None:
        return labelled
    merged = merge_maps([base, labelled], notes=f'{base.notes}; + session {source}')
    merged.map_id = base.map_id  # the same map, one session more
    return merged


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    return run_main(parser, command, argv)


if __name__ == '__main__':
    sys.exit(main())
