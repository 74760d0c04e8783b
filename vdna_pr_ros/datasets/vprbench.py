"""
VPR-Bench dataset folders: ``<root>/ref/``, ``<root>/query/``, ``ground_truth_new.npy``.

``ground_truth_new.npy`` is a pickled object array of rows ``[query_index, [ref indices]]``
indexing the images of ``query/`` and ``ref/`` in their (numeric) name order.
"""

from __future__ import annotations

from pathlib import Path

from vdna_pr_ros.datasets.base import list_images, PlaceDataset
from vdna_pr_ros.evaluation.ground_truth import gt_from_vprbench_npy

VPRBENCH_GT_NAME = 'ground_truth_new.npy'


def load_vprbench(root: str | Path, name: str | None = None) -> PlaceDataset:
    """Load a VPR-Bench dataset folder; ``ref/`` is the map."""
    root = Path(root)
    maps, queries = list_images(root / 'ref'), list_images(root / 'query')
    gt = gt_from_vprbench_npy(root / VPRBENCH_GT_NAME, num_queries=len(queries),
                              num_map=len(maps))
    return PlaceDataset(name=name or f'vprbench:{root.name}', map_images=maps,
                        query_images=queries, ground_truth=gt,
                        map_source=str(root / 'ref'), query_source=str(root / 'query'))
