"""
Build reference maps: source -> backbone -> sliding-window VDNA -> descriptor -> map file.

A map records, in ``descriptor_config``, everything needed to compute comparable descriptors
later (the node reads it back): the backbone config and id, the calibration (ranges included,
so a map built with domain calibration is self-contained), the method config and L.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Protocol

import numpy as np
import torch

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.config import BackboneConfig, Config, DescriptorConfig
from vdna_pr_ros.errors import ArtefactFormatError
from vdna_pr_ros.features.windows import TraverseWindows
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.vdna.calibration import Calibration

logger = logging.getLogger(__name__)

#: Keys of descriptor_config that must match for two descriptors to be comparable.
COMPAT_KEYS = ('method', 'selection', 'quantiles', 'checkpoint_id', 'backbone_id',
               'calibration_id', 'bins', 'seq_len', 'encoder_id')


class DescribedMethod(Protocol):
    """What a map records of a descriptor method (a :class:`vdna_pr_ros.methods.Method`)."""

    name: str

    def describe(self) -> dict:
        """Return what a map must record to be searchable with this method."""


def descriptor_config(cfg: Config, backbone: Backbone, calib: Calibration,
                      method: DescribedMethod, seq_len: int) -> dict:
    """Return the map's record of how its descriptors were made (compatibility, rebuild)."""
    desc = method.describe()
    return {
        **desc,
        'backbone_id': backbone.backbone_id,
        'calibration_id': calib.calibration_id,
        'bins': calib.bins,
        'seq_len': int(seq_len),
        'backbone': dataclasses.asdict(cfg.backbone),
        # the method that ran: a default vdna-pr may have fallen back to vdna-quantile
        'descriptor': {**dataclasses.asdict(cfg.descriptor), 'method': method.name},
        'calibration': {'layer_names': list(calib.layer_names),
                        'neurons_per_layer': list(calib.neurons_per_layer),
                        'range_scale': calib.range_scale, 'n_images': calib.n_images,
                        'source': calib.source,
                        'lo': calib.lo.tolist(), 'hi': calib.hi.tolist()},
    }


def compat_subset(config: dict) -> dict:
    """Return the comparable keys of a descriptor config (what a map is checked against)."""
    return {key: config[key] for key in COMPAT_KEYS if key in config}


def map_backbone_config(db: MapDatabase) -> BackboneConfig:
    """Return the backbone config the map was built with."""
    return BackboneConfig(**db.descriptor_config['backbone'])


def map_descriptor_config(db: MapDatabase) -> DescriptorConfig:
    """Return the descriptor (method) config the map was built with."""
    return DescriptorConfig(**db.descriptor_config['descriptor'])


def map_calibration(db: MapDatabase) -> Calibration:
    """Rebuild the calibration stored in the map, verifying its id."""
    conf = db.descriptor_config
    try:
        rec = conf['calibration']
        calib = Calibration(conf['backbone_id'], tuple(rec['layer_names']),
                            tuple(rec['neurons_per_layer']), int(conf['bins']),
                            torch.tensor(rec['lo'], dtype=torch.float32),
                            torch.tensor(rec['hi'], dtype=torch.float32),
                            float(rec['range_scale']), int(rec['n_images']), rec['source'])
    except (KeyError, TypeError) as err:
        raise ArtefactFormatError(f'map {db.map_id} carries no usable calibration ({err}); '
                                  'rebuild it with vdna-pr-map') from err
    if calib.calibration_id != conf['calibration_id']:
        raise ArtefactFormatError(f'map {db.map_id}: stored calibration does not match its id '
                                  f'{conf["calibration_id"]}; the file is damaged')
    return calib


def build_map(windows: TraverseWindows, method: DescribedMethod, config: dict, seq_len: int,
              every_n: int = 1, notes: str = '', robot: str = '',
              session: str = '') -> MapDatabase:
    """
    One map entry per ``every_n``-th window of a streamed traverse, labelled robot / session.

    The map takes the windows' descriptor array as its storage (no copy): ``windows`` must not
    be changed afterwards.
    """
    keep = slice(None, None, max(1, every_n))  # a view: the descriptors are not copied
    frames = windows.window_frames[keep]
    poses = None
    if windows.poses is not None:
        poses = np.full((len(frames), 7), np.nan)
        poses[:, :3] = windows.poses[frames[:, -1]]
        # orientation is not tracked per frame: identity where the position is known
        known = np.isfinite(poses[:, :3]).all(axis=1)
        poses[known, 3:] = (0.0, 0.0, 0.0, 1.0)
    meta = windows.meta or {}
    db = MapDatabase(windows.descriptors.shape[1], seq_len, config, notes=notes)
    names = np.asarray(windows.names, dtype=object)
    db.extend(windows.descriptors[keep], windows.stamps_ns[frames],
              source=meta.get('source', ''), topic=meta.get('topic', ''),
              frame_names=names[frames], frame_indices=frames, poses=poses, robot=robot,
              session=session, adopt=True)
    logger.info('map: %d entries of dim %d from %d frames (%s)', len(db), db.dim,
                len(windows), method.name)
    return db
