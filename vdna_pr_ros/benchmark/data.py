"""
Benchmark inputs: per-dataset calibration and cached per-frame features of frame ranges.

Both come from the one traverse service (:mod:`vdna_pr_ros.pipeline.traverse`): caches live
under ``cache_dir/<dataset>/`` with its key scheme, a calibration made on the map traverse
when the dataset names no calibration file, and one
:class:`~vdna_pr_ros.features.frames.TraverseFeatures` folder per traverse holding what the
table's methods need (the union of their declared needs), so the whole table costs one
backbone pass per traverse, and a rerun none.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import logging
from pathlib import Path
import re
import time

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.benchmark.spec import BenchSpec, DatasetSpec, MethodSpec
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import DatasetError, VdnaPrError
from vdna_pr_ros.features.frames import FrameEncoder, TraverseFeatures
from vdna_pr_ros.methods import build_method, method_class
from vdna_pr_ros.pipeline.assembly import load_calibration
from vdna_pr_ros.pipeline.traverse import SourceSpec, traverse_features
from vdna_pr_ros.vdna.calibration import Calibration

LOG = logging.getLogger(__name__)


@dataclass
class DatasetRun:
    """The prepared inputs of one dataset."""

    spec: DatasetSpec
    calibration: Calibration
    calibration_file: str
    map_feats: TraverseFeatures
    query_feats: TraverseFeatures
    seconds: dict


def slug(text: str) -> str:
    """Return a file-name-safe form of a label."""
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', text).strip('_') or 'x'


def frame_range(path: str, ds: DatasetSpec) -> SourceSpec:
    """Return the dataset's frames ``start:stop`` of one traverse, as a source."""
    return SourceSpec(path, start_frame=ds.start, stop_frame=ds.stop)


def method_config(spec: MethodSpec, selection: str | None = None,
                  checkpoint: str | None = None) -> DescriptorConfig:
    """Return the descriptor config of a table row (optionally another selection)."""
    return DescriptorConfig(method=spec.method, selection=spec.selection if selection is None
                            else selection, quantiles=spec.quantiles,
                            checkpoint=spec.checkpoint if checkpoint is None else checkpoint)


def _wanted_local_layer(spec: BenchSpec, calibration_meta: dict) -> str | None:
    """Return the local-feature layer the table's methods need (the first of several)."""
    layers = []
    for m in spec.methods:
        try:
            layer = build_method(method_config(m), calibration_meta).local_layer
        except VdnaPrError:
            continue
        if layer and layer not in layers:
            layers.append(layer)
    if len(layers) > 1:
        LOG.warning('methods ask for local features of %s; extracting %r only', layers,
                    layers[0])
    return layers[0] if layers else None


def wanted_needs(spec: BenchSpec) -> set[str]:
    """Union of the per-frame features the table's (loadable) methods declare."""
    needs: set[str] = set()
    for name in {m.method for m in spec.methods} | set(spec.layer_methods):
        try:
            needs |= method_class(name).needs
        except VdnaPrError:
            continue
    return needs


def prepare_dataset(spec: BenchSpec, ds: DatasetSpec, backbone: Backbone) -> DatasetRun:
    """Calibrate (or load the calibration), then extract (or load) both traverses' features."""
    cfg = spec.config
    cache = Path(spec.cache_dir) / slug(ds.name)
    times = {}
    start = time.perf_counter()
    dataset_cfg = replace(cfg, vdna=replace(cfg.vdna, calibration=ds.calibration))
    calib = load_calibration(dataset_cfg, backbone, source=frame_range(ds.map, ds),
                             cache_dir=cache)
    times['calibration_s'] = time.perf_counter() - start
    encoder = FrameEncoder(backbone, calib, _wanted_local_layer(spec, calib.meta()),
                           wanted_needs(spec))
    feats = []
    for which, path in (('map', ds.map), ('query', ds.query)):
        start = time.perf_counter()
        feats.append(traverse_features(frame_range(path, ds), encoder, cfg.backbone.batch_size,
                                       cache))
        times[f'{which}_features_s'] = time.perf_counter() - start
    map_feats, query_feats = feats
    if len(map_feats) != len(query_feats):
        raise DatasetError(f'{ds.name}: the map has {len(map_feats)} frames and the queries '
                           f'{len(query_feats)}; frame-aligned ground truth needs equal counts')
    return DatasetRun(ds, calib, ds.calibration or str(cache), map_feats, query_feats, times)
