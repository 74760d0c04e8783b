"""``vdna-pr-eval``: Recall@N of a method, map traverse vs query traverse (or a saved map)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from vdna_pr_ros.cli.common import (add_config_options, add_source_options, add_verify_options,
                                    config_from_args, config_option_names, run_main,
                                    source_from_args, verify_from_args)
from vdna_pr_ros.cli.matching_options import add_matching_options, apply_matching_options
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.evaluation import (format_table, gt_from_vprbench_npy, RECALL_VALUES,
                                    window_ground_truth, write_results_json)
from vdna_pr_ros.evaluation.evaluate import (evaluate_method, GroundTruthSpec, score_ranking,
                                             window_frames, write_plots)
from vdna_pr_ros.evaluation.matched import (describe_matching, matched_ranking,
                                            precision_block)
from vdna_pr_ros.evaluation.operating import closure_calibration, recall_at_precision
from vdna_pr_ros.evaluation.verified import format_verified, source_pairs, verify_results
from vdna_pr_ros.maps.entry_frames import entry_windows
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_record import (calibrated_ratio, CALIBRATED_SCORE,
                                         stored_statistics)
from vdna_pr_ros.maps.settings import merge_with_map
from vdna_pr_ros.matching.decision import ClosureCalibration
from vdna_pr_ros.methods import METHODS
from vdna_pr_ros.pipeline.assembly import assemble
from vdna_pr_ros.pipeline.traverse import (describe_traverse, require_window, scratch_dir,
                                           traverse_windows)
from vdna_pr_ros.verification import extractor_settings, MapFrames
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer


def parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(prog='vdna-pr-eval', description=__doc__)
    add_config_options(p)
    add_source_options(p, 'map', 'map (reference traverse)')
    add_source_options(p, 'query', 'queries')
    gt = p.add_argument_group('ground truth (one of)')
    gt.add_argument('--tolerance-frames', type=int,
                    help='map frame j is a positive of query frame i when |i - j| <= this')
    gt.add_argument('--radius-m', type=float, help='positives within this many metres (poses)')
    gt.add_argument('--gt-npy', help='VPR-Bench ground_truth_new.npy')
    gt.add_argument('--gt-csv', help='CSV with query_index,map_index columns')
    gt.add_argument('--window-gt', choices=('any', 'last'), default='any',
                    help='a map window is a positive of a query window when any of its frames '
                    'is a positive of any query window frame (any, default, as SeqVLAD) or '
                    'when their newest frames are (last)')
    p.add_argument('--map-seq-len', type=int, help='frames per map window (default --seq-len)')
    p.add_argument('--query-seq-len', type=int,
                   help='frames per query window (default --seq-len)')
    p.add_argument('--map', help='a saved map from vdna-pr-map, instead of --map-source (its '
                   'backbone, calibration and method are used)')
    p.add_argument('--json', help='write results (documented schema) to this JSON file')
    p.add_argument('--plots', help='folder for recall@N, PR and match-strip PNGs')
    p.add_argument('--cache-dir', help='reuse/write per-frame feature caches here (on disk; '
                   'without it frames are streamed and nothing is kept)')
    p.add_argument('--dataset', default='', help='dataset name shown in tables')
    p.add_argument('--list-methods', action='store_true', help='print method names and exit')
    add_matching_options(p)
    p.add_argument('--target-precision', type=float,
                   help='choose the ratio threshold that reaches this precision (e.g. 0.99) on '
                   'this pair (a calibration pair, never the evaluation data)')
    p.add_argument('--write-threshold', metavar='MAP',
                   help='with --target-precision: store the chosen threshold in this map file '
                   '(the node then uses it by default)')
    p.add_argument('--verify', action='store_true', help='also verify the best candidates '
                   'geometrically and report precision/recall with and without verification')
    p.add_argument('--accept-distance', type=float,
                   help='operating point without verification (default node.accept_distance)')
    add_verify_options(p)
    return p


def command(args: argparse.Namespace) -> int:
    """Extract features for both traverses once, rank, score, report."""
    if args.list_methods:
        print('\n'.join(sorted(METHODS)))
        return 0
    cfg = apply_matching_options(args, config_from_args(args))
    verify_from_args(args, cfg)
    if args.accept_distance is not None:
        cfg.node.accept_distance = args.accept_distance
    if args.write_threshold and args.target_precision is None:
        raise ConfigError('--write-threshold needs --target-precision (e.g. 0.99)')
    if args.target_precision is not None and not 0 < args.target_precision <= 1:
        raise ConfigError(f'--target-precision must be in (0, 1], got {args.target_precision}')
    map_spec, query_spec = source_from_args(args, 'map'), source_from_args(args, 'query')
    gt_spec = GroundTruthSpec(args.tolerance_frames, args.radius_m, args.gt_npy, args.gt_csv,
                              args.window_gt)
    if args.gt_npy:  # a foreign or crafted file is refused before the feature pass
        gt_from_vprbench_npy(args.gt_npy, report=False)
    if args.map:
        if query_spec is None:
            raise ConfigError('--query-source is required with --map')
        return _evaluate_saved_map(args, cfg, query_spec, gt_spec)
    if map_spec is None or query_spec is None:
        raise ConfigError('--map-source and --query-source are both required (or --map)')
    map_len = args.map_seq_len or cfg.vdna.seq_len
    query_len = args.query_seq_len or cfg.vdna.seq_len
    require_window(map_spec, map_len, 'map source')
    require_window(query_spec, query_len, 'query source')
    plots = {'thumbs'} if args.plots else set()
    # methods that never bin (GAP, SeqSLAM, VLAD) need no calibration pass either
    parts = assemble(cfg, source=map_spec, extra_needs=plots)
    backbone, calib, method, encoder = parts.backbone, parts.calibration, parts.method, \
        parts.encoder
    batch = cfg.backbone.batch_size
    with scratch_dir(None) as scratch:
        sides = [describe_traverse(spec, encoder, method, length, batch, scratch,
                                   args.cache_dir, bool(plots), fit=fit)
                 for spec, length, fit in ((map_spec, map_len, True),
                                           (query_spec, query_len, False))]
        results, gt = evaluate_method(
            method, *sides, gt_spec, map_len, query_len, dataset=args.dataset or map_spec.path,
            descriptor={'backbone': backbone.describe(),
                        'calibration': None if calib is None else calib.source},
            matching=cfg.matching, overwrite_map=True)
        if args.verify:
            cfg = dataclasses.replace(cfg, verify=resolve_layer(cfg.verify,
                                                                backbone.layer_names))
            dense = DenseDescriber.from_config(cfg.verify, backbone.layer_names, backbone)
            pairs = source_pairs(map_spec.open_frames(), cfg.verify,
                                 window_frames(sides[0], map_len), results, query_len, dense)
            _verify(cfg, results, gt, query_spec, window_frames(sides[1], query_len), pairs,
                    dense=dense)
        return _report(args, results, (gt, *sides), gt)


#: Options that name a map-defining setting, as ``section.field`` -> option (from the schema).
MAP_OPTIONS = config_option_names()


def _given(args: argparse.Namespace) -> set[str]:
    """Return the ``section.field`` keys set on the command line."""
    given = {key for key, opt in MAP_OPTIONS.items()
             if getattr(args, opt[2:].replace('-', '_'), None) is not None}
    return given | ({'backbone.kind', 'backbone.weights'} if args.backbone else set())


def _evaluate_saved_map(args, cfg, query_spec, gt_spec) -> int:
    """Score queries against a saved map with the map's own descriptor pipeline."""
    db = MapDatabase.load(args.map)
    require_window(query_spec, args.query_seq_len or db.seq_len, 'query source')
    if args.calibration:
        raise ConfigError(f'--calibration {args.calibration!r} conflicts with --map '
                          f'{args.map!r}, which carries its own calibration; drop it')
    given = _given(args)
    cfg = merge_with_map(cfg, db, given, MAP_OPTIONS, f'--map {args.map!r}', args.map)
    # the map's calibration, whatever a config file names: its descriptors were binned so
    cfg = dataclasses.replace(cfg, vdna=dataclasses.replace(cfg.vdna, calibration=''))
    parts = assemble(cfg, map_db=db, needed_by='a saved map')
    method, encoder = parts.method, parts.encoder
    db.check_compatible(parts.compat(db.seq_len), f'--map {args.map!r}')
    # --seq-len cannot change the map's windows; it is the queries' L, like the node's
    query_len = args.query_seq_len or (cfg.vdna.seq_len if 'vdna.seq_len' in given
                                       else db.seq_len)
    query = traverse_windows(query_spec, encoder, method, query_len, cfg.backbone.batch_size,
                             args.cache_dir)
    # a compact map holds projected descriptors: match in its space
    queries = db.project(query.descriptors)
    k = min(max(RECALL_VALUES), len(db))
    ratio = calibrated_ratio(db)
    distances, ranked, found = matched_ranking(db.descriptors, queries, cfg.matching, k,
                                               stored_statistics(db), ratio)
    map_windows, note = entry_windows(db, query.stamps_ns)
    if note:
        print(f'note: {note}')
    frame_gt = gt_spec.frame_gt_counts(int(map_windows.max()) + 1, len(query))
    gt = window_ground_truth(frame_gt, query.window_frames, map_windows, gt_spec.window_rule)
    results = score_ranking(method.name, ranked, distances, gt, len(db),
                            dataset=args.dataset or args.map, map_source=args.map,
                            query_source=query_spec.path, ground_truth=gt_spec.describe(),
                            descriptor={**db.descriptor_config, 'query_seq_len': query_len,
                                        'matching': describe_matching(cfg.matching, ratio)},
                            precision=precision_block(found, gt, cfg.matching.agree_k))
    if args.verify:
        if db.local_features is None:
            raise ConfigError(f'--verify: the map {args.map} holds no local features; rebuild '
                              'it with vdna-pr-map (local features are on by default)')
        cfg = dataclasses.replace(cfg, verify=dataclasses.replace(
            cfg.verify, **extractor_settings(db.local_features.info)))
        frames = MapFrames(db)
        backbone = parts.backbone
        _verify(cfg, results, gt, query_spec, query.window_frames,
                lambda entry, n, speed=1.0, depth=1: frames.pairs(entry, n, speed, depth,
                                                                  query_len), db,
                DenseDescriber.from_config(cfg.verify, backbone.layer_names, backbone))
    return _report(args, results, None, gt)


def _verify(cfg, results: dict, gt, query_spec, query_windows: np.ndarray, pairs_of,
            db: MapDatabase | None = None, dense: DenseDescriber | None = None) -> None:
    """Add ``results['extra']['verification']`` (see evaluation.verified)."""
    if cfg.verify.features == 'none':
        raise ConfigError('--verify needs local features: --local-features orb or sift')
    results['extra']['verification'] = verify_results(
        cfg.verify, cfg.node.accept_distance, results, gt, query_spec.open_frames(),
        query_windows, pairs_of, calibration=ClosureCalibration.of_map(db), dense=dense)


def _report(args, results: dict, plot_inputs, gt) -> int:
    print(format_table(results))
    if 'precision' in results:
        _print_precision(results['precision'])
    if args.target_precision is not None:
        _choose_threshold(args, results, gt)
    rec = results['recall']['all_queries']
    if 'verification' in results['extra']:
        print(format_verified(results['extra']['verification']))
    shown = '  '.join(f'Recall@{n} {100 * rec[n]:.1f}' for n in ('1', '5') if n in rec)
    print(f'{shown}  (all {results["counts"]["queries"]} queries; map '
          f'{results["counts"]["map_entries"]} entries; PR AUC {results["pr"]["auc"]:.3f})')
    if args.json:
        write_results_json(args.json, results)
        print(f'wrote {args.json}')
    if args.plots and plot_inputs is not None:
        for path in write_plots(results, *plot_inputs, args.plots):
            print(f'wrote {path}')
    return 0


def _print_precision(block: dict) -> None:
    op = block['operating_point']
    print(f'accepted {op["accepted"]} of the queries ({100 * op["accepted_fraction"]:.1f} %), '
          f'{100 * op["precision"]:.1f} % of them correct (recall {100 * op["recall"]:.1f}); '
          f'recall at 100 % precision {100 * block["recall_at_100_precision"]:.1f}, at 99 % '
          f'{100 * block["recall_at_99_precision"]:.1f} (score: {block["score"]})')


def _choose_threshold(args, results: dict, gt) -> None:
    """Pick the ratio threshold for the target precision; optionally store it in a map."""
    if 'precision' not in results:
        raise ConfigError('--target-precision needs a method with descriptors (the matching '
                          'stage computes the ratio score)')
    per_query = results['per_query']
    ratio = results['precision']['per_query']['score']
    best_ok = [rank == 0 for rank in per_query['first_correct_rank']]
    recall, threshold = recall_at_precision(ratio, best_ok, gt.has_positive,
                                            args.target_precision)
    if threshold is None:
        raise ConfigError(f'no ratio threshold reaches precision {args.target_precision} on '
                          'this pair; lower --target-precision or use longer sequences')
    print(f'ratio threshold for precision {args.target_precision}: {threshold:.4f} (recall '
          f'{100 * recall:.1f} on this pair)')
    fallback, confidence = closure_calibration(ratio, best_ok, gt.has_positive)
    print(f'fallback ratio threshold (100 % precision without verification): {fallback:.4f}; '
          f'confidence P(correct) = logistic({confidence.intercept:.3f} + '
          f'{confidence.slope:.3f} log ratio)')
    if args.write_threshold:
        db = MapDatabase.load(args.write_threshold)
        db.acceptance = {'score': CALIBRATED_SCORE, 'threshold': threshold,
                         'fallback_threshold': fallback, 'confidence': confidence.to_dict(),
                         'target_precision': args.target_precision,
                         'recall_on_calibration_pair': recall,
                         'calibration_pair': [results['map_source'], results['query_source']],
                         'matching': results['descriptor'].get('matching', {})}
        db.save(args.write_threshold)
        print(f'wrote the threshold into {args.write_threshold}')


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    return run_main(parser, command, argv)


if __name__ == '__main__':
    sys.exit(main())
