"""
One start-up assembly: config (+ map) -> backbone, calibration, method, frame encoder.

The node (:class:`~vdna_pr_ros.pipeline.live.LivePipeline`), ``vdna-pr-map``,
``vdna-pr-eval`` and the benchmark all build their descriptor pipeline here, so that the
rules below hold for every one of them:

- the calibration is ``vdna.calibration`` when set, else the one a map carries, else a
  domain calibration on the given traverse (methods that never bin need none);
- a descriptor method is refused where descriptors are needed (maps, the node);
- :meth:`Assembly.record` is what a map stores to check that descriptors are comparable.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import logging
import os
from pathlib import Path
from typing import Iterable

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.config import Config
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.maps.build import compat_subset, descriptor_config, map_calibration
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.methods import build_method, Method, method_class
from vdna_pr_ros.pipeline.traverse import (calibration_for, load_backbone, method_meta,
                                           SourceSpec)
from vdna_pr_ros.vdna.calibration import Calibration

LOG = logging.getLogger(__name__)


@dataclass
class Assembly:
    """The parts every descriptor of one configuration is computed with."""

    cfg: Config
    backbone: Backbone
    calibration: Calibration | None
    method: Method | None = None
    encoder: FrameEncoder | None = None

    def record(self, seq_len: int | None = None) -> dict:
        """Return the ``descriptor_config`` a map built with these parts stores."""
        return descriptor_config(self.cfg, self.backbone, self.calibration, self.method,
                                 seq_len or self.cfg.vdna.seq_len)

    def compat(self, seq_len: int | None = None) -> dict:
        """Return the part of :meth:`record` that must match for descriptors to be comparable."""
        return compat_subset(self.record(seq_len))


def backbone_threads(cfg: Config) -> Config:
    """
    Leave one CPU to the worker when the node runs two threads and backbone.threads is 0.

    Measured on two cores (bench/bench_node.py): a two-thread backbone beside the worker
    sustains 25 Hz, a one-thread one 30 Hz, because the library's own threads then no longer
    compete with the window, search and verification for the second core.
    """
    if cfg.node.pipeline_threads < 2 or cfg.backbone.threads:
        return cfg
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
    threads = max(1, (cpus or 1) - 1)
    LOG.info('backbone.threads 0 with node.pipeline_threads 2: the backbone uses %d CPU '
             'thread(s), leaving one to the worker', threads)
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, threads=threads))


def load_calibration(cfg: Config, backbone: Backbone, map_db: MapDatabase | None = None,
                     source: SourceSpec | None = None,
                     cache_dir: str | Path | None = None) -> Calibration:
    """``vdna.calibration``, else the map's, else a domain calibration on ``source``."""
    if cfg.vdna.calibration:
        return calibration_for(cfg, backbone, None)
    if map_db is not None:
        calib = map_calibration(map_db)  # a new session must bin like the map's
        calib.check_backbone(backbone)
        return calib
    if source is None:
        raise ConfigError(
            'no calibration: set vdna.calibration to a calibration file from '
            'vdna-pr-calibrate (online mode without a map needs one)')
    return calibration_for(cfg, backbone, source, cache_dir)


def descriptor_method(cfg: Config, backbone: Backbone, calib: Calibration | None,
                      needed_by: str | None = None) -> Method:
    """Build ``descriptor.method``; ``needed_by`` (e.g. 'a map') refuses pure matchers."""
    method = build_method(cfg.descriptor, method_meta(backbone, calib))
    if needed_by and not method.has_descriptor:
        raise ConfigError(
            f'method {method.name!r} is a matcher without descriptors; {needed_by} needs a '
            'descriptor method such as vdna-quantile or vdna-pr')
    return method


def assemble(cfg: Config, *, map_db: MapDatabase | None = None,
             source: SourceSpec | None = None, needed_by: str | None = None,
             extra_needs: Iterable[str] = (), cache_dir: str | Path | None = None) -> Assembly:
    """
    Build backbone, calibration, method and frame encoder for ``cfg``.

    ``map_db`` supplies the calibration when ``vdna.calibration`` is unset (its settings must
    already be merged into ``cfg``); ``source`` is calibrated on otherwise. Methods that never
    bin (GAP, SeqSLAM, VLAD) get no calibration at all.
    """
    backbone = load_backbone(cfg)
    counts = 'counts' in method_class(cfg.descriptor.method).needs
    calib = load_calibration(cfg, backbone, map_db, source, cache_dir) if counts or \
        map_db is not None or needed_by else None
    method = descriptor_method(cfg, backbone, calib, needed_by)
    encoder = FrameEncoder(backbone, calib, method.local_layer,
                           method.needs | set(extra_needs))
    return Assembly(cfg, backbone, calib, method, encoder)
