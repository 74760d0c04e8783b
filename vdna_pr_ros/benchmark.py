"""Methods x datasets benchmark: one backbone pass per traverse feeds every method.

For each dataset the map traverse is calibrated (or a calibration file is loaded), the features
of both traverses are extracted once into a cache keyed by source, frame range, calibration id
and local-feature layer, and every method of the table, of the sequence-length study and of the
per-layer study ranks map windows from those features. A method that cannot run (unknown name,
missing checkpoint, a layer without positions for VLAD, too many places for exact EMD) becomes
a row marked not applicable with the reason. See :mod:`vdna_pr_ros.benchmark_spec` for the
YAML and :mod:`vdna_pr_ros.benchmark_report` for the outputs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
import hashlib
import logging
from pathlib import Path
import re
import time
from typing import Iterator

import numpy as np

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.benchmark_spec import BenchSpec, DatasetSpec, MethodSpec
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError, DatasetError, VdnaPrError
from vdna_pr_ros.evaluation.ground_truth import gt_from_frame_tolerance
from vdna_pr_ros.evaluation.recall import evaluate_ranking
from vdna_pr_ros.evaluation.report import make_results, write_results_json
from vdna_pr_ros.features import extract_features, FrameEncoder, TraverseFeatures
from vdna_pr_ros.io.sources import open_source
from vdna_pr_ros.methods import build_method, iter_windows, Method, window_frame_ids
from vdna_pr_ros.vdna.calibration import calibrate, Calibration

LOG = logging.getLogger(__name__)
RECALL_NS = (1, 5, 10, 20)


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

    def r(self, n: int) -> float | None:
        """Recall@n in [0, 1], None when not applicable."""
        return self.recall.get(str(n)) if self.status == 'ok' else None


@dataclass
class DatasetRun:
    """The prepared inputs of one dataset."""

    spec: DatasetSpec
    calibration: Calibration
    calibration_file: str
    map_feats: TraverseFeatures
    query_feats: TraverseFeatures
    seconds: dict


def _slug(text: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', text).strip('_') or 'x'


def _frames(path: str, start: int, stop: int) -> Iterator:
    """Frames ``start:stop`` of a source (stop 0 = to the end), in order."""
    for frame in open_source(path):
        if stop and frame.index >= stop:
            return
        if frame.index >= start:
            yield frame


def _batches(frames: Iterator, size: int) -> Iterator[list[np.ndarray]]:
    batch = []
    for frame in frames:
        batch.append(frame.rgb)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _source_key(path: str, start: int, stop: int) -> str:
    text = f'{Path(path).resolve()}|{start}|{stop}'
    return f'{_slug(Path(path).name)}-{hashlib.sha256(text.encode()).hexdigest()[:8]}'


def dataset_calibration(ds: DatasetSpec, backbone: Backbone, bins: int, range_scale: float,
                        cache: Path, batch_size: int) -> tuple[Calibration, str]:
    """Load the dataset's calibration file (bins and all), or calibrate on its map (cached)."""
    if ds.calibration:
        calib = Calibration.load(ds.calibration)
        calib.check_backbone(backbone)
        if calib.bins != bins:
            # a trained encoder is tied to its calibration id: keep the file's bins
            LOG.warning('%s: calibration %s has %d bins (config: %d); using %d', ds.name,
                        ds.calibration, calib.bins, bins, calib.bins)
        return calib, ds.calibration
    digest = hashlib.sha256(f'{backbone.backbone_id}|{bins}|{range_scale}'.encode())
    path = cache / f'calibration-{_source_key(ds.map, ds.start, ds.stop)}-' \
                   f'{digest.hexdigest()[:8]}.pt'
    if path.is_file():
        calib = Calibration.load(path)
        calib.check_backbone(backbone)
        return calib, str(path)
    LOG.info('%s: calibrating on the map traverse %s', ds.name, ds.map)
    calib = calibrate(backbone, _batches(_frames(ds.map, ds.start, ds.stop), batch_size), bins,
                      range_scale, f'{ds.map} frames {ds.start}:{ds.stop or "end"}')
    calib.save(path)
    return calib, str(path)


def traverse_features(path: str, ds: DatasetSpec, backbone: Backbone, calib: Calibration,
                      local_layer: str | None, cache: Path,
                      batch_size: int) -> TraverseFeatures:
    """Load or extract the features of frames ``start:stop`` of one traverse (cached)."""
    folder = cache / f'{_source_key(path, ds.start, ds.stop)}-{calib.calibration_id}-' \
                     f'{_slug(local_layer or "nolocal")}'
    if (folder / 'meta.json').is_file():
        feats = TraverseFeatures.load(folder)
        feats.check_calibration(calib)
        return feats
    encoder = FrameEncoder(backbone, calib, local_layer)
    feats = extract_features(encoder, _frames(path, ds.start, ds.stop), batch_size, path)
    feats.save(folder)
    return TraverseFeatures.load(folder)


def method_config(spec: MethodSpec, selection: str | None = None,
                  checkpoint: str | None = None) -> DescriptorConfig:
    """Return the descriptor config of a table row (optionally another selection)."""
    return DescriptorConfig(method=spec.method, selection=spec.selection if selection is None
                            else selection, quantiles=spec.quantiles,
                            checkpoint=spec.checkpoint if checkpoint is None else checkpoint)


def size_label(method: Method, feats: TraverseFeatures, seq_len: int) -> str:
    """Descriptor size per window as the paper writes it (e.g. N x 4 for VDNA-PR)."""
    own = getattr(method, 'size_label', None)
    if callable(own):
        return own(seq_len)
    n = int(method.neurons.numel())
    known = {'vdna-quantile': f'{n} x {method.cfg.quantiles}',
             'vdna-emd': f'{n} x {method.calib["bins"]}', 'gap': f'{n}'}
    if method.name in known:
        return known[method.name]
    code_dim = method.describe().get('code_dim')
    if method.name == 'vdna-pr' and code_dim:
        return f'{n} x {code_dim}'
    first = next(iter_windows(feats, seq_len, chunk=1))
    return ' x '.join(str(d) for d in method.describe_windows(first).shape[1:])


def evaluate(method: Method, run: DatasetRun, map_len: int, query_len: int, top_k: int,
             max_places: int = 0, out: Path | None = None, label: str = '') -> Cell:
    """Rank every query window of a dataset and compute Recall@N."""
    m_ids = window_frame_ids(len(run.map_feats), map_len)
    q_ids = window_frame_ids(len(run.query_feats), query_len)
    if max_places and m_ids.size > max_places:
        raise ConfigError(f'{method.name} is limited to {max_places} map places (max_places); '
                          f'this map has {m_ids.size}')
    gt = gt_from_frame_tolerance(q_ids, m_ids, run.spec.tolerance)
    start = time.perf_counter()
    dist, idx = method.rank(run.map_feats, run.query_feats, map_len, query_len,
                            min(top_k, m_ids.size))
    seconds = time.perf_counter() - start
    recall, pr = evaluate_ranking(idx, dist, gt, [n for n in RECALL_NS if n <= top_k])
    if out is not None:
        results = make_results(
            method=method.name, dataset=run.spec.name, map_source=run.spec.map,
            query_source=run.spec.query, recall=recall, pr=pr, ranked_indices=idx,
            ranked_distances=dist, num_map=m_ids.size, ground_truth=gt.source,
            descriptor={**method.describe(), 'map_len': map_len, 'query_len': query_len},
            timing={'rank_s': seconds, 'per_query_ms': 1e3 * seconds / max(1, q_ids.size)},
            extra={'label': label})
        write_results_json(out, results)
    return Cell('ok', recall=recall.to_dict()['with_positive'], seconds=seconds,
                map_entries=int(m_ids.size), queries=int(q_ids.size),
                size=size_label(method, run.map_feats, map_len))


class MethodPool:
    """Built and map-fitted methods of one dataset, shared by the table and the studies."""

    def __init__(self, calibration_meta: dict) -> None:
        """Start empty; methods are built on first use."""
        self.meta = calibration_meta
        self._methods: dict[tuple, Method | VdnaPrError] = {}

    def get(self, cfg: DescriptorConfig) -> Method:
        """Build (once) the method ``cfg`` describes; re-raise its build error every time."""
        key = tuple(sorted(asdict(cfg).items()))
        if key not in self._methods:
            try:
                self._methods[key] = build_method(cfg, self.meta)
            except VdnaPrError as err:
                self._methods[key] = err
        found = self._methods[key]
        if isinstance(found, VdnaPrError):
            raise found
        return found


def _na(err: Exception) -> Cell:
    LOG.warning('not applicable: %s', err)
    return Cell('n/a', reason=str(err))


def run_cell(pool: MethodPool, fitted: set, cfg: DescriptorConfig, run: DatasetRun,
             lengths: tuple[int, int], top_k: int, max_places: int = 0,
             out: Path | None = None, label: str = '') -> Cell:
    """Build, fit (once per dataset) and evaluate one method; n/a with the reason on failure."""
    try:
        method = pool.get(cfg)
        if id(method) not in fitted:
            if method.local_layer and method.local_layer != run.map_feats.meta.get('local_layer'):
                raise ConfigError(
                    f'{method.name} needs the local features of {method.local_layer!r}, the '
                    f'benchmark extracted {run.map_feats.meta.get("local_layer")!r}; run the '
                    'methods of another local layer in a separate benchmark')
            method.fit(run.map_feats)
            fitted.add(id(method))
        return evaluate(method, run, *lengths, top_k, max_places, out, label)
    except VdnaPrError as err:
        return _na(err)


def _wanted_local_layer(spec: BenchSpec, pool: MethodPool) -> str | None:
    layers = []
    for m in spec.methods:
        try:
            layer = pool.get(method_config(m)).local_layer
        except VdnaPrError:
            continue
        if layer and layer not in layers:
            layers.append(layer)
    if len(layers) > 1:
        LOG.warning('methods ask for local features of %s; extracting %r only', layers,
                    layers[0])
    return layers[0] if layers else None


def prepare_dataset(spec: BenchSpec, ds: DatasetSpec, backbone: Backbone) -> DatasetRun:
    """Calibrate, then extract (or load) both traverses' features."""
    cfg = spec.config
    cache = Path(spec.cache_dir) / _slug(ds.name)
    times = {}
    start = time.perf_counter()
    calib, calib_file = dataset_calibration(ds, backbone, cfg.vdna.bins, cfg.vdna.range_scale,
                                            cache, cfg.backbone.batch_size)
    times['calibration_s'] = time.perf_counter() - start
    pool = MethodPool(calib.meta())
    layer = _wanted_local_layer(spec, pool)
    feats = []
    for which, path in (('map', ds.map), ('query', ds.query)):
        start = time.perf_counter()
        feats.append(traverse_features(path, ds, backbone, calib, layer, cache,
                                       cfg.backbone.batch_size))
        times[f'{which}_features_s'] = time.perf_counter() - start
    map_feats, query_feats = feats
    if len(map_feats) != len(query_feats):
        raise DatasetError(f'{ds.name}: the map has {len(map_feats)} frames and the queries '
                           f'{len(query_feats)}; frame-aligned ground truth needs equal counts')
    return DatasetRun(ds, calib, calib_file, map_feats, query_feats, times)


def _lengths(m: MethodSpec, seq_len: int) -> tuple[int, int]:
    return (m.map_len or seq_len, m.query_len or seq_len)


def table_rows(spec: BenchSpec, run: DatasetRun, pool: MethodPool, fitted: set,
               out: Path) -> dict[str, Cell]:
    """Every table row on one dataset."""
    cells = {}
    for m in spec.methods:
        LOG.info('%s: %s', run.spec.name, m.label)
        cells[m.label] = run_cell(pool, fitted, method_config(m), run,
                                  _lengths(m, spec.config.vdna.seq_len), spec.top_k,
                                  m.max_places, out / f'{_slug(m.label)}.json', m.label)
    return cells


def sequence_rows(spec: BenchSpec, run: DatasetRun, pool: MethodPool,
                  fitted: set) -> dict[str, dict[str, Cell]]:
    """Sequence-length study: label -> 'map/query' -> cell."""
    by_label = {m.label: m for m in spec.methods}
    rows = {}
    for label in spec.sequence_methods:
        m = by_label[label]
        rows[label] = {f'{a}/{b}': run_cell(pool, fitted, method_config(m), run, (a, b),
                                            spec.top_k, m.max_places)
                       for a, b in spec.sequence_lengths}
    return rows


def layer_rows(spec: BenchSpec, run: DatasetRun, pool: MethodPool,
               fitted: set) -> dict[str, list[Cell]]:
    """Per-layer study: method -> one cell per single layer (1-based order)."""
    seq_len = spec.config.vdna.seq_len
    n_layers = len(run.calibration.layer_names)
    rows = {}
    for name in spec.layer_methods:
        base = MethodSpec(label=name, method=name,
                          checkpoint=spec.layer_checkpoints.get(name, ''))
        rows[name] = [run_cell(pool, fitted, method_config(base, str(i + 1)), run,
                               (seq_len, seq_len), spec.top_k) for i in range(n_layers)]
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
    out = Path(spec.out_dir)
    results = {'backbone_id': backbone.backbone_id, 'datasets': {}, 'table': {},
               'sequence_study': {}, 'layer_study': {}}
    for ds in chosen:
        try:
            run = prepare_dataset(spec, ds, backbone)
        except VdnaPrError as err:
            LOG.error('%s cannot be prepared: %s', ds.name, err)
            results['datasets'][ds.name] = {'map': ds.map, 'query': ds.query, 'error': str(err)}
            results['table'][ds.name] = {m.label: Cell('n/a', f'dataset {ds.name!r} could not '
                                                              f'be prepared: {err}')
                                         for m in spec.methods}
            continue
        pool, fitted = MethodPool(run.calibration.meta()), set()
        results['datasets'][ds.name] = _dataset_info(run)
        results['table'][ds.name] = table_rows(spec, run, pool, fitted,
                                               out / 'results' / _slug(ds.name))
        if studies:
            results['sequence_study'][ds.name] = sequence_rows(spec, run, pool, fitted)
            results['layer_study'][ds.name] = layer_rows(spec, run, pool, fitted)
            results['layer_names'] = list(run.calibration.layer_names)
    results['total_s'] = time.perf_counter() - wall
    return results


def _dataset_info(run: DatasetRun) -> dict:
    ds = run.spec
    return {'map': ds.map, 'query': ds.query, 'tolerance': ds.tolerance, 'start': ds.start,
            'stop': ds.stop, 'frames': len(run.map_feats),
            'first_frame': run.map_feats.names[0], 'last_frame': run.map_feats.names[-1],
            'calibration_id': run.calibration.calibration_id, 'bins': run.calibration.bins,
            'calibration_file': run.calibration_file,
            'calibration_source': run.calibration.source,
            'local_layer': run.map_feats.meta.get('local_layer'), **run.seconds}


def with_overrides(spec: BenchSpec, checkpoints: dict[str, str],
                   calibration: str = '') -> BenchSpec:
    """Give each method name's rows (and the layer study) a checkpoint file.

    ``calibration`` (optional) replaces every dataset's calibration: a trained encoder only
    accepts features binned with the calibration it was trained with.
    """
    methods = [replace(m, checkpoint=checkpoints.get(m.method, m.checkpoint))
               for m in spec.methods]
    layer = {**spec.layer_checkpoints,
             **{k: v for k, v in checkpoints.items() if k in spec.layer_methods}}
    datasets = [replace(d, calibration=calibration or d.calibration) for d in spec.datasets]
    return replace(spec, methods=methods, layer_checkpoints=layer, datasets=datasets)
