"""
Methods x datasets benchmark: one backbone pass per traverse feeds every method.

For each dataset the map traverse is calibrated (or a calibration file is loaded) and both
traverses' features are extracted once (:mod:`vdna_pr_ros.benchmark.data`); every method of
the table, of the sequence-length study and of the per-layer study then ranks map windows from
those features. A method that cannot run (unknown name, missing checkpoint, a layer without
positions for VLAD, too many places for exact EMD) becomes a cell marked not applicable with the
reason. See :mod:`vdna_pr_ros.benchmark.spec` for the YAML and
:mod:`vdna_pr_ros.benchmark.report` for the outputs.

Every cell is scored by the one evaluation path (:mod:`vdna_pr_ros.evaluation.evaluate`);
descriptors are streamed from the cache through the same window as the node, reading only the
features each method declares. One shortcut keeps the studies cheap without changing any
number: a method whose descriptor is columns of another's (:meth:`Method.column_slice`, e.g.
the quantile VDNA of a neuron selection) is sliced from it, computed once per traverse and
window length.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
import logging
from pathlib import Path
import time
from typing import Iterator

import numpy as np

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.benchmark.data import (DatasetRun, frame_range, method_config,
                                        prepare_dataset, slug)
from vdna_pr_ros.benchmark.spec import BenchSpec, DEFAULT_WINDOW_RULE, MethodSpec
from vdna_pr_ros.config import Config, DescriptorConfig
from vdna_pr_ros.errors import ConfigError, VdnaPrError
from vdna_pr_ros.evaluation.evaluate import (evaluate_method, GroundTruthSpec, rank_windows,
                                             Side, window_frames, window_ids)
from vdna_pr_ros.evaluation.report import write_results_json
from vdna_pr_ros.evaluation.verified import source_pairs, verify_results
from vdna_pr_ros.features.windows import TraverseWindows
from vdna_pr_ros.methods import build_method, Method
from vdna_pr_ros.pipeline.traverse import windows_of
from vdna_pr_ros.verification.dense_describer import DenseDescriber, resolve_layer

LOG = logging.getLogger(__name__)


@dataclass
class Cell:
    """One method on one dataset: recall figures, or the reason it could not run."""

    status: str  # 'ok' or 'n/a'
    reason: str = ''
    recall: dict = field(default_factory=dict)  # str(N) -> recall over queries with positive
    seconds: float = 0.0
    map_entries: int = 0
    queries: int = 0
    size: str = ''
    #: With the matching stage: ``r100p`` (recall at 100 % precision), and with verification
    #: ``r100p_verified`` and ``verified_queries`` (rank 1 verified).
    precision: dict = field(default_factory=dict)

    def r(self, n: int) -> float | None:
        """Return Recall@n in [0, 1], None when not applicable."""
        return self.recall.get(str(n)) if self.status == 'ok' else None


def _key(cfg: DescriptorConfig) -> tuple:
    return tuple(sorted(asdict(cfg).items()))


class DatasetBench:
    """Per-dataset state: built and map-fitted methods, finished cells, shared descriptors."""

    def __init__(self, run: DatasetRun, top_k: int, config: Config | None = None,
                 window_rule: str = DEFAULT_WINDOW_RULE, backbone: Backbone | None = None,
                 ) -> None:
        """
        Start with nothing built; ``config`` gives the matching and verify sections.

        ``backbone``: the dense stage's (verify.dense; None: frames too small for local
        features stay not verifiable).
        """
        self.run, self.top_k, self.window_rule = run, top_k, window_rule
        self.backbone = backbone
        self.config = config or Config()
        self.meta = run.calibration.meta()
        self._methods: dict[tuple, Method | VdnaPrError] = {}
        self._cells: dict[tuple, Cell] = {}
        self._windows: dict[tuple, TraverseWindows] = {}

    def method(self, cfg: DescriptorConfig) -> Method:
        """Build (once) and fit (once) the method ``cfg`` describes; re-raise its error."""
        key = _key(cfg)
        if key not in self._methods:
            try:
                method = build_method(cfg, self.meta)
                if method.name != cfg.method:  # a default that fell back: not this row's method
                    raise ConfigError(f'{cfg.method} does not fit these features (it would fall '
                                      f'back to {method.name}; see the log)')
                self._check_local(method)
                method.fit(self.run.map_feats)
                self._methods[key] = method
            except VdnaPrError as err:
                self._methods[key] = err
        found = self._methods[key]
        if isinstance(found, VdnaPrError):
            raise found
        return found

    def _check_local(self, method: Method) -> None:
        have = self.run.map_feats.meta.get('local_layer')
        if method.local_layer and method.local_layer != have:
            raise ConfigError(f'{method.name} needs the local features of '
                              f'{method.local_layer!r}, the benchmark extracted {have!r}; run '
                              'the methods of another local layer in a separate benchmark')

    def windows(self, method: Method, which: int, seq_len: int) -> TraverseWindows:
        """Window descriptors of the map (0) or query (1) traverse, computed once."""
        key = (_key(method.cfg), which, seq_len)
        if key not in self._windows:
            sliced = method.column_slice()
            if sliced is not None:
                base_cfg, cols, scale = sliced
                full = self.windows(self.method(base_cfg), which, seq_len)
                self._windows[key] = replace(full, descriptors=full.descriptors[:, cols] * scale)
            else:
                feats = (self.run.map_feats, self.run.query_feats)[which]
                self._windows[key] = windows_of(feats, method, seq_len)
        return self._windows[key]

    def sides(self, method: Method, map_len: int, query_len: int) -> tuple[Side, Side]:
        """Return what the evaluation ranks: streamed windows, or cached frames (matchers)."""
        if not method.has_descriptor:
            return self.run.map_feats, self.run.query_feats
        return self.windows(method, 0, map_len), self.windows(method, 1, query_len)

    def rank(self, method: Method, map_len: int, query_len: int,
             k: int) -> tuple[np.ndarray, np.ndarray]:
        """Rank map windows for every query window (the evaluation's own ranking step)."""
        return rank_windows(method, *self.sides(method, map_len, query_len), map_len,
                            query_len, k)

    def cell(self, cfg: DescriptorConfig, lengths: tuple[int, int], max_places: int = 0,
             out: Path | None = None, label: str = '', pipeline: str = 'plain') -> Cell:
        """Evaluate one method at one map/query length pair (once); n/a with the reason."""
        key = (_key(cfg), lengths, max_places, pipeline)
        if key not in self._cells or out is not None:
            try:
                self._cells[key] = self._evaluate(self.method(cfg), *lengths, max_places, out,
                                                  label, pipeline)
            except VdnaPrError as err:
                LOG.warning('not applicable: %s', err)
                self._cells[key] = Cell('n/a', reason=str(err))
        return self._cells[key]

    def _evaluate(self, method: Method, map_len: int, query_len: int, max_places: int,
                  out: Path | None, label: str, pipeline: str = 'plain') -> Cell:
        run = self.run
        places = window_ids(run.map_feats, map_len).size
        if max_places and places > max_places:
            raise ConfigError(f'{method.name} is limited to {max_places} map places '
                              f'(max_places); this map has {places}')
        if pipeline != 'plain' and not method.has_descriptor:
            raise ConfigError(f'{method.name} has no window descriptors for the matching stage '
                              f'(pipeline {pipeline!r})')
        start = time.perf_counter()
        sides = self.sides(method, map_len, query_len)
        matching = None if pipeline == 'plain' else self.config.matching
        if pipeline == 'normalised':  # domain normalisation without sequence matching
            matching = replace(matching, sequence_length=1)
        gt_spec = GroundTruthSpec(run.spec.tolerance, window_rule=self.window_rule)
        results, gt = evaluate_method(method, *sides, gt_spec,
                                      map_len, query_len, dataset=run.spec.name,
                                      extra={'label': label}, k=self.top_k, matching=matching)
        precision = {}
        if matching is not None:
            precision['r100p'] = results['precision']['recall_at_100_precision']
        if pipeline == 'verified':
            scores = self._verify(results, gt, sides, map_len, query_len)
            results['extra']['verification'] = scores
            precision['r100p_verified'] = scores['with_verification']['recall_at_100_precision']
            precision['verified_queries'] = scores['verified_queries']
        seconds = time.perf_counter() - start
        if out is not None:
            write_results_json(out, results)
        size = method.size_label(map_len)
        if size is None:
            size = str(sides[0].descriptors.shape[1])
        return Cell('ok', recall=results['recall']['with_positive'], seconds=seconds,
                    map_entries=results['counts']['map_entries'],
                    queries=results['counts']['queries'], size=size, precision=precision)

    def _verify(self, results: dict, gt, sides: tuple[Side, Side], map_len: int,
                query_len: int) -> dict:
        """Verify the ranking on the dataset's own frames (read again, only those claimed)."""
        verify = self.config.verify
        if verify.features == 'none' or not verify.enabled:
            raise ConfigError('pipeline verified needs verify.enabled and local features '
                              '(verify.features orb or sift)')
        ds = self.run.spec
        dense = None
        if self.backbone is not None:
            names = self.backbone.layer_names
            verify = resolve_layer(verify, names)
            dense = DenseDescriber.from_config(verify, names, self.backbone)
        pairs = source_pairs(_positions(ds.map, ds), verify, window_frames(sides[0], map_len),
                             results, query_len, dense)
        return verify_results(verify, self.config.node.accept_distance, results, gt,
                              _positions(ds.query, ds), window_frames(sides[1], query_len),
                              pairs, dense=dense)


def _positions(path: str, ds) -> Iterator:
    """Yield the dataset's frames of one traverse, numbered from the range's start (0)."""
    for frame in frame_range(path, ds).open_frames():
        yield frame._replace(index=frame.index - ds.start)


def _lengths(m: MethodSpec, seq_len: int) -> tuple[int, int]:
    return (m.map_len or seq_len, m.query_len or seq_len)


def table_rows(spec: BenchSpec, bench: DatasetBench, out: Path) -> dict[str, Cell]:
    """Evaluate every table row on one dataset."""
    cells = {}
    for m in spec.methods:
        LOG.info('%s: %s', bench.run.spec.name, m.label)
        cells[m.label] = bench.cell(method_config(m), _lengths(m, spec.config.vdna.seq_len),
                                    m.max_places, out / f'{slug(m.label)}.json', m.label,
                                    m.pipeline)
    return cells


def sequence_rows(spec: BenchSpec, bench: DatasetBench) -> dict[str, dict[str, Cell]]:
    """Run the sequence-length study: label -> 'map/query' -> cell."""
    by_label = {m.label: m for m in spec.methods}
    rows = {}
    for label in spec.sequence_methods:
        m = by_label[label]
        LOG.info('%s: sequence lengths of %s', bench.run.spec.name, label)
        rows[label] = {f'{a}/{b}': bench.cell(method_config(m), (a, b), m.max_places)
                       for a, b in spec.sequence_lengths}
    return rows


def layer_rows(spec: BenchSpec, bench: DatasetBench) -> dict[str, list[Cell]]:
    """Run the per-layer study: method -> one cell per single layer (1-based order)."""
    seq_len = spec.config.vdna.seq_len
    rows = {}
    for name in spec.layer_methods:
        LOG.info('%s: single layers of %s', bench.run.spec.name, name)
        base = MethodSpec(label=name, method=name,
                          checkpoint=spec.layer_checkpoints.get(name, ''))
        rows[name] = [bench.cell(method_config(base, str(i + 1)), (seq_len, seq_len))
                      for i in range(len(bench.run.calibration.layer_names))]
    return rows


def train_baselines(spec: BenchSpec, backbone: Backbone) -> None:
    """Train the trainable baselines whose checkpoint file does not exist yet."""
    for m in spec.methods:
        if m.train is None or not m.checkpoint or Path(m.checkpoint).is_file():
            continue
        if m.method != 'seqvlad-frozen':
            raise ConfigError(f'methods entry {m.label!r}: a train: section is only supported '
                              f'for seqvlad-frozen, not {m.method!r}')
        from vdna_pr_ros.baselines.seqvlad_train import train_from_sources
        LOG.info('training %s into %s', m.label, m.checkpoint)
        train_from_sources(backbone, m.train, m.selection, spec.config, m.checkpoint)


def _dataset_info(run: DatasetRun, window_rule: str) -> dict:
    ds = run.spec
    return {'map': ds.map, 'query': ds.query, 'tolerance': ds.tolerance, 'start': ds.start,
            'stop': ds.stop, 'frames': len(run.map_feats),
            'first_frame': run.map_feats.names[0], 'last_frame': run.map_feats.names[-1],
            'calibration_id': run.calibration.calibration_id, 'bins': run.calibration.bins,
            'calibration_file': run.calibration_file,
            'calibration_source': run.calibration.source,
            'local_layer': run.map_feats.meta.get('local_layer'), 'window_rule': window_rule,
            **run.seconds}


def _failed_dataset(spec: BenchSpec, results: dict, ds, err: VdnaPrError) -> None:
    LOG.error('%s cannot be prepared: %s', ds.name, err)
    results['datasets'][ds.name] = {'map': ds.map, 'query': ds.query, 'error': str(err)}
    results['table'][ds.name] = {
        m.label: Cell('n/a', f'dataset {ds.name!r} could not be prepared: {err}')
        for m in spec.methods}


def run_benchmark(spec: BenchSpec, datasets: list[str] | None = None,
                  studies: bool = True) -> dict:
    """Run the table (and the studies) on every dataset; return the results dict."""
    wall = time.perf_counter()
    backbone = build_backbone(spec.config.backbone)
    try:
        train_baselines(spec, backbone)
    except VdnaPrError as err:
        LOG.warning('training a baseline failed; its rows will be n/a: %s', err)
    chosen = [d for d in spec.datasets if not datasets or d.name in datasets]
    if not chosen:
        raise ConfigError(f'no dataset named {datasets}; datasets: '
                          f'{[d.name for d in spec.datasets]}')
    results = {'backbone_id': backbone.backbone_id, 'window_rule': spec.window_rule,
               'datasets': {}, 'table': {},
               'sequence_study': {}, 'layer_study': {}}
    for ds in chosen:
        try:
            run = prepare_dataset(spec, ds, backbone)
        except VdnaPrError as err:
            _failed_dataset(spec, results, ds, err)
            continue
        bench = DatasetBench(run, spec.top_k, spec.config, spec.window_rule, backbone)
        results['datasets'][ds.name] = _dataset_info(run, spec.window_rule)
        results['table'][ds.name] = table_rows(spec, bench,
                                               Path(spec.out_dir) / 'results' / slug(ds.name))
        if studies:
            results['sequence_study'][ds.name] = sequence_rows(spec, bench)
            results['layer_study'][ds.name] = layer_rows(spec, bench)
            results['layer_names'] = list(run.calibration.layer_names)
    results['total_s'] = time.perf_counter() - wall
    return results


def with_overrides(spec: BenchSpec, checkpoints: dict[str, str],
                   calibration: str = '') -> BenchSpec:
    """
    Give each method name's rows (and the layer study) a checkpoint file.

    ``calibration`` (optional) replaces every dataset's calibration: a trained encoder only
    accepts features binned with the calibration it was trained with.
    """
    methods = [replace(m, checkpoint=checkpoints.get(m.method, m.checkpoint))
               for m in spec.methods]
    layer = {**spec.layer_checkpoints,
             **{k: v for k, v in checkpoints.items() if k in spec.layer_methods}}
    datasets = [replace(d, calibration=calibration or d.calibration) for d in spec.datasets]
    return replace(spec, methods=methods, layer_checkpoints=layer, datasets=datasets)
