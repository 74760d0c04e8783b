"""
Settings of a run that uses a saved map: the map's record merged with what the user set.

A map records the backbone, descriptor and calibration it was built with. A run that searches
it takes every field the user did not set from the map, field by field (setting
``backbone.threads`` keeps the map's model), applies the purely runtime ones the user set
(threads, batch size), and refuses any other field the user set to a value that differs from
the map's, naming both values: descriptors computed otherwise would not be comparable.
The model is the exception: a map knows it by name and content hash, not by path
(:mod:`vdna_pr_ros.maps.model_search`), so other weights paths of the same model are accepted.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Callable

from vdna_pr_ros.config import BackboneConfig, Config, DescriptorConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.model_search import check_model, locate_model

LOG = logging.getLogger(__name__)
#: Fields that change how fast descriptors are computed, never their values.
RUNTIME_FIELDS = frozenset({'backbone.threads', 'backbone.batch_size'})
#: Fields checked by content, not path (a checkpoint may move; its id must match).
CHECKED_BY_ID = frozenset({'descriptor.checkpoint'})
#: Backbone kinds whose ``weights`` name a file or folder: checked by name and hash
#: (model_search), not path. Other kinds' weights (a tiny-random seed) are values compared.
MODEL_FILE_KINDS = frozenset({'onnx', 'dinov2'})


def _merge_section(section: str, user: object, stored: object, is_set: Callable[[str], bool],
                   conflicts: list[tuple[str, object, object]],
                   by_content: frozenset = CHECKED_BY_ID) -> object:
    changes = {}
    for f in dataclasses.fields(user):
        key = f'{section}.{f.name}'
        mine, theirs = getattr(user, f.name), getattr(stored, f.name)
        if not is_set(key):
            changes[f.name] = theirs
        elif mine != theirs and key not in RUNTIME_FIELDS | by_content:
            conflicts.append((key, mine, theirs))
    return dataclasses.replace(user, **changes)


def _model_here(backbone: BackboneConfig, record: dict, user_set: bool,
                map_path: str | None, where: str) -> BackboneConfig:
    """Check the user's model against the map's, or find the map's model on this machine."""
    backbone_id = str(record.get('backbone_id', ''))
    if user_set:
        check_model(backbone.weights, backbone_id, where)
        return backbone
    found = locate_model(backbone.weights, backbone_id, map_path, where)
    return dataclasses.replace(backbone, weights=found)


def merge_with_map(cfg: Config, db: MapDatabase, explicit: set[str] | None = None,
                   names: dict[str, str] | None = None, where: str = 'the map',
                   map_path: str | None = None) -> Config:
    """
    Return ``cfg`` with the map's backbone, descriptor, bins (and L when unset) filled in.

    ``explicit``: the ``section.field`` keys the user set (None: every field that differs
    from the schema default). ``names`` shows a key as the user wrote it (``--bins``).
    ``map_path`` (the map file) is where the search for its model starts.
    Raises ConfigError listing every conflicting field with both values.
    """
    record = db.descriptor_config
    defaults = Config()

    def is_set(key: str) -> bool:
        if explicit is not None:
            return key in explicit
        section, _, name = key.partition('.')
        return getattr(getattr(cfg, section), name) != getattr(getattr(defaults, section), name)

    conflicts: list[tuple[str, object, object]] = []
    changes = {}
    model_file = record.get('backbone', {}).get('kind') in MODEL_FILE_KINDS
    if 'backbone' in record:
        changes['backbone'] = _merge_section(
            'backbone', cfg.backbone, BackboneConfig(**record['backbone']), is_set, conflicts,
            CHECKED_BY_ID | {'backbone.weights'} if model_file else CHECKED_BY_ID)
    if 'descriptor' in record:
        changes['descriptor'] = _merge_section('descriptor', cfg.descriptor,
                                               DescriptorConfig(**record['descriptor']),
                                               is_set, conflicts)
    vdna = cfg.vdna
    if 'bins' in record:
        if is_set('vdna.bins') and vdna.bins != record['bins']:
            conflicts.append(('vdna.bins', vdna.bins, record['bins']))
        vdna = dataclasses.replace(vdna, bins=int(record['bins']))
    if not is_set('vdna.seq_len'):
        vdna = dataclasses.replace(vdna, seq_len=db.seq_len)
    changes['vdna'] = vdna
    if conflicts:
        shown = names or {}
        text = '; '.join(f'{shown.get(key, key)} {mine!r} (map: {theirs!r})'
                         for key, mine, theirs in conflicts)
        raise ConfigError(
            f'settings conflict with {where}, which was built otherwise: {text}. Leave them '
            "unset to use the map's, or rebuild the map with them")
    if model_file and 'backbone' in changes:
        changes['backbone'] = _model_here(changes['backbone'], record,
                                          is_set('backbone.weights'), map_path, where)
    for section in ('backbone', 'descriptor'):
        if section in changes and changes[section] != getattr(cfg, section):
            LOG.info("%s: using the map's settings %s", section, changes[section])
    return dataclasses.replace(cfg, **changes)
