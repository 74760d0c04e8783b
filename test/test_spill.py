"""Spilled window descriptors: on disk while a map is built, the same map as from memory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.errors import ArtefactFormatError
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_file import MAP_KIND
from vdna_pr_ros.memory import spill
from vdna_pr_ros.memory.spill import DiskRows, is_mapped, release_pages, row_chunks


def rows(n: int = 50, dim: int = 24, seed: int = 0) -> np.ndarray:
    """Return random float32 descriptors."""
    return np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)


def test_disk_rows_round_trip_and_passes_give_the_same_values(tmp_path: Path):
    x = rows()
    spool = DiskRows(tmp_path / 'w.f32')
    for start in range(0, len(x), 7):
        spool.add(x[start:start + 7])
    mapped = spool.array()
    assert is_mapped(mapped) and is_mapped(np.asarray(mapped[3:9])) and not is_mapped(x)
    assert np.array_equal(mapped, x)
    seen = np.concatenate([chunk.copy() for _, chunk in row_chunks(mapped, rows=8)])
    assert np.array_equal(seen, x)  # released pages come back from the file when read again
    release_pages(mapped)
    assert np.array_equal(mapped, x)
    release_pages(x)  # not mapped: nothing to do
    assert DiskRows(tmp_path / 'empty.f32').array().shape == (0, 0)


def test_a_map_of_spilled_descriptors_saves_in_chunks_and_loads_equal(tmp_path, monkeypatch):
    monkeypatch.setattr(spill, 'CHUNK_BYTES', 10 * 24 * 4)  # ten rows per chunk
    x = rows()
    spool = DiskRows(tmp_path / 'w.f32')
    spool.add(x)
    db = MapDatabase(24, 2)
    db.extend(spool.array(), np.arange(100).reshape(50, 2), source='bag', adopt=True)
    assert is_mapped(db.descriptors)
    db.save(tmp_path / 'm.pt')
    meta, tensors = load_artefact(tmp_path / 'm.pt', MAP_KIND, 3)
    assert meta['descriptor_chunks'] == 5 and 'descriptors' not in tensors
    loaded = MapDatabase.load(tmp_path / 'm.pt')
    assert np.array_equal(loaded.descriptors, x) and loaded.source_names == ('bag',)
    # a damaged chunk is caught by the checksum
    tensors['descriptors.00002'] = tensors['descriptors.00002'] + 1
    save_artefact(tmp_path / 'bad.pt', MAP_KIND, 3, meta, tensors)
    with pytest.raises(ArtefactFormatError, match='checksum'):
        MapDatabase.load(tmp_path / 'bad.pt')


def test_version_2_maps_with_one_descriptor_tensor_still_load(tmp_path: Path):
    db = MapDatabase(24, 2)
    db.extend(rows(), np.arange(100).reshape(50, 2))
    db.save(tmp_path / 'm.pt')
    meta, tensors = load_artefact(tmp_path / 'm.pt', MAP_KIND, 3)
    chunks = [tensors.pop(f'descriptors.{i:05d}') for i in range(meta.pop('descriptor_chunks'))]
    tensors['descriptors'] = torch.cat(chunks)
    meta['checksum'] = tensors_checksum(tensors)
    save_artefact(tmp_path / 'v2.pt', MAP_KIND, 2, meta, tensors)
    assert np.array_equal(MapDatabase.load(tmp_path / 'v2.pt').descriptors, db.descriptors)
