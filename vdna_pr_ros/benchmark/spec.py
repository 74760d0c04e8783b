"""
The benchmark YAML: which methods run on which datasets, and the two studies.

Layout (every key but ``datasets`` and ``methods`` optional)::

    shared: ../shared                  # {shared} in paths; env VDNA_PR_SHARED overrides
    cache_dir: runs/bench/cache        # feature caches + calibrations, reused across runs
    out_dir: runs/bench                # table.md, results.json, layers_r1.png, results/
    top_k: 20
    window_rule: any                   # ground truth of windows: 'any' frame pair or 'last'
    backbone: {kind: onnx, weights: '{shared}/models/mobilenet_v2_1.0_224.onnx'}
    vdna: {bins: 500, seq_len: 5}      # any Config section may appear (backbone, vdna, train)
    datasets:
      - {name: gardens_point, map: '{shared}/data/gardens_point/day_right',
         query: '{shared}/data/gardens_point/day_left', tolerance: 2}
      - {name: nordland, map: ..., query: ..., tolerance: 1, start: 1904}  # frames 1904..end
    methods:
      - {label: GAP (single frame), method: gap, selection: '-1', map_len: 1, query_len: 1}
      - {label: VDNA exact EMD, method: vdna-emd, max_places: 250}
      - {label: VDNA quantile + node pipeline, method: vdna-quantile, pipeline: verified}
      - {label: SeqVLAD_frozen, method: seqvlad-frozen, checkpoint: runs/seqvlad.pt,
         train: {map: ..., query: ..., stop: 1904}}   # trained first when the file is absent
    sequence_study: {methods: [VDNA quantile, SeqVLAD_calib], lengths: [[1, 5], [5, 1], ...]}
    layer_study: {methods: [vdna-quantile]}

``pipeline`` (per method, default ``plain``): ``matched`` runs the node's matching stage (the
``matching`` section: domain normalisation, sequence matching, acceptance) and adds recall at
100 % precision; ``normalised`` runs it with ``sequence_length`` 1 (domain normalisation and
acceptance, each window on its own); ``verified`` adds geometric verification (the
``verify`` section) and recall at 100 % precision with it, scored by the node's rule
(``vdna-pr-eval --verify``).
Relative paths are relative to the working directory. Map frame i and query frame i of a
dataset show the same place; positives are within ``tolerance`` frames. ``window_rule``
(default ``any``, the rule of ``vdna-pr-eval``) says how that applies to windows: ``any``, a
map window is a positive when any of its frames is a positive of any frame of the query window
(the SeqVLAD convention); ``last``, only the newest frames of the two windows are compared.
Every table states the rule it was made under.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
import os
from pathlib import Path
from typing import Any

import yaml

from vdna_pr_ros.config import Config, config_from_dict
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.evaluation.ground_truth import WINDOW_RULES

DEFAULT_LENGTHS = ((1, 5), (5, 1), (5, 5), (15, 15), (25, 25))
#: What a method row runs after ranking (see the module docstring).
PIPELINES = ('plain', 'normalised', 'matched', 'verified')
#: Field annotations (strings under postponed evaluation) checked by type when parsing.
_SCALARS = {'int': int, 'str': str, 'float': (int, float)}
TOP_KEYS = {'shared', 'cache_dir', 'out_dir', 'top_k', 'window_rule', 'datasets', 'methods',
            'sequence_study', 'layer_study'}
#: The ground-truth rule of windows when a benchmark YAML does not name one.
DEFAULT_WINDOW_RULE = 'any'


@dataclass
class DatasetSpec:
    """One map traverse and one query traverse of the same route, aligned frame by frame."""

    name: str
    map: str  # noqa: A003 (the YAML key)
    query: str
    #: Positives: map windows whose last frame is within this many frames of the query's.
    tolerance: int = 1
    #: Frames ``start:stop`` of both traverses (e.g. a validation part); stop 0 = to the end.
    start: int = 0
    stop: int = 0
    #: Calibration artefact; empty: calibrate on the map traverse (cached, recorded).
    calibration: str = ''


@dataclass
class TrainSpec:
    """Where a trainable baseline learns (the training domain, never an evaluation set)."""

    map: str  # noqa: A003 (the YAML key)
    query: str
    start: int = 0
    stop: int = 0


@dataclass
class MethodSpec:
    """One row of the table: a registered method with its options."""

    label: str
    method: str
    selection: str = 'all'
    #: Window lengths; 0 = ``vdna.seq_len``.
    map_len: int = 0
    query_len: int = 0
    checkpoint: str = ''
    quantiles: int = 4
    #: Reported as not applicable above this many map windows (0 = no limit).
    max_places: int = 0
    train: TrainSpec | None = None
    #: plain (ranking only), normalised (+ the matching stage on single windows), matched
    #: (+ the node's matching stage) or verified (+ geometric verification).
    pipeline: str = 'plain'


@dataclass
class BenchSpec:
    """The whole benchmark: config sections, datasets, table rows and studies."""

    config: Config
    datasets: list[DatasetSpec]
    methods: list[MethodSpec]
    cache_dir: str = 'runs/bench/cache'
    out_dir: str = 'runs/bench'
    top_k: int = 20
    #: How frame ground truth applies to windows (``ground_truth.WINDOW_RULES``).
    window_rule: str = DEFAULT_WINDOW_RULE
    #: Labels (of ``methods``) run at every length pair of ``sequence_lengths``.
    sequence_methods: list[str] = field(default_factory=list)
    sequence_lengths: list[tuple[int, int]] = field(
        default_factory=lambda: list(DEFAULT_LENGTHS))
    #: Method names run with each single layer as the selection (paper Fig. 3).
    layer_methods: list[str] = field(default_factory=list)
    #: Checkpoints for the layer study's trained methods (method name -> path).
    layer_checkpoints: dict[str, str] = field(default_factory=dict)
    source: str = ''


def _expand(value: Any, shared: str) -> Any:
    if isinstance(value, str):
        return value.replace('{shared}', shared)
    if isinstance(value, list):
        return [_expand(v, shared) for v in value]
    if isinstance(value, dict):
        return {k: _expand(v, shared) for k, v in value.items()}
    return value


def _build(cls: type, data: Any, where: str) -> Any:
    """Dataclass ``cls`` from a mapping, rejecting unknown keys and wrong scalar types."""
    if not isinstance(data, dict):
        raise ConfigError(f'{where}: expected a mapping, got {data!r}')
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f'{where}: unknown key(s) {unknown}; valid keys: {sorted(known)}')
    for name, value in data.items():
        kind = known[name].type
        if kind in _SCALARS and not isinstance(value, _SCALARS[kind]):
            raise ConfigError(f'{where}.{name}: expected {kind}, got {value!r}')
        if kind == 'int' and (isinstance(value, bool) or value < 0):
            raise ConfigError(f'{where}.{name}: expected an integer >= 0, got {value!r}')
    try:
        return cls(**data)
    except TypeError as err:
        raise ConfigError(f'{where}: {err}') from None


def _method(data: Any, index: int) -> MethodSpec:
    where = f'methods[{index}]'
    if isinstance(data, dict) and isinstance(data.get('train'), dict):
        data = {**data, 'train': _build(TrainSpec, data['train'], f'{where}.train')}
    spec = _build(MethodSpec, data, where)
    spec.selection = str(spec.selection)
    if spec.pipeline not in PIPELINES:
        raise ConfigError(f'{where}.pipeline {spec.pipeline!r} is not one of {list(PIPELINES)}')
    return spec


def _lengths(values: Any) -> list[tuple[int, int]]:
    out = []
    for pair in values:
        if isinstance(pair, int):
            pair = (pair, pair)
        if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                or not all(isinstance(v, int) and v >= 1 for v in pair)):
            raise ConfigError(f'sequence_study.lengths: {pair!r} is not a length L >= 1 or a '
                              '[map_len, query_len] pair')
        out.append((int(pair[0]), int(pair[1])))
    return out


def _studies(data: dict, labels: list[str]) -> dict:
    seq = data.pop('sequence_study', None) or {}
    layer = data.pop('layer_study', None) or {}
    for name, section, keys in (('sequence_study', seq, {'methods', 'lengths'}),
                                ('layer_study', layer, {'methods', 'checkpoints'})):
        if not isinstance(section, dict) or set(section) - keys:
            raise ConfigError(f'{name}: expected a mapping with keys {sorted(keys)}, got '
                              f'{section!r}')
    missing = [m for m in seq.get('methods', []) if m not in labels]
    if missing:
        raise ConfigError(f'sequence_study.methods {missing} are not labels of methods; '
                          f'labels: {labels}')
    out = {'sequence_methods': list(seq.get('methods', [])),
           'layer_methods': list(layer.get('methods', [])),
           'layer_checkpoints': dict(layer.get('checkpoints', {}) or {})}
    if 'lengths' in seq:
        out['sequence_lengths'] = _lengths(seq['lengths'])
    return out


def bench_from_dict(data: dict, shared: str | None = None, source: str = '') -> BenchSpec:
    """Validate a parsed benchmark YAML (see the module docstring)."""
    if not isinstance(data, dict):
        raise ConfigError(f'benchmark config {source!r}: expected a mapping, got {data!r}')
    sections = {f.name for f in fields(Config)}
    unknown = sorted(set(data) - sections - TOP_KEYS)
    if unknown:
        raise ConfigError(f'benchmark config {source!r}: unknown key(s) {unknown}; valid keys: '
                          f'{sorted(TOP_KEYS)} and the config sections {sorted(sections)}')
    data = dict(data)
    shared = shared or os.environ.get('VDNA_PR_SHARED') or data.get('shared') or '../shared'
    data.pop('shared', None)
    data = _expand(data, str(shared))
    config = config_from_dict({k: data.pop(k) for k in list(data) if k in sections})
    for key in ('datasets', 'methods'):
        if not isinstance(data.get(key), list) or not data[key]:
            raise ConfigError(f'benchmark config {source!r}: {key!r} must be a non-empty list')
    datasets = [_build(DatasetSpec, d, f'datasets[{i}]')
                for i, d in enumerate(data.pop('datasets'))]
    methods = [_method(m, i) for i, m in enumerate(data.pop('methods'))]
    labels = [m.label for m in methods]
    for what, names in (('method label', labels), ('dataset name', [d.name for d in datasets])):
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f'benchmark config {source!r}: duplicate {what}(s) {dup}')
    studies = _studies(data, labels)
    spec = _build(BenchSpec, {'config': config, 'datasets': datasets, 'methods': methods,
                              **studies, **data, 'source': source}, 'benchmark config')
    if spec.top_k < 1:
        raise ConfigError(f'top_k must be >= 1, got {spec.top_k!r}')
    if spec.window_rule not in WINDOW_RULES:
        raise ConfigError(f'benchmark config {source!r}: window_rule {spec.window_rule!r} is not '
                          f'one of {list(WINDOW_RULES)} (any: any frame pair of the two '
                          'windows; last: their newest frames)')
    return spec


def load_bench(path: str | Path, shared: str | None = None) -> BenchSpec:
    """Read and validate a benchmark YAML file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f'benchmark config {str(path)!r} does not exist') from None
    except yaml.YAMLError as err:
        raise ConfigError(f'benchmark config {str(path)!r} is not valid YAML: {err}') from err
    return bench_from_dict(data, shared, str(path))
