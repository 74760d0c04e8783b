"""Map databases (descriptors + per-entry metadata) and their exact / approximate search."""

from vdna_pr_ros.maps.entries import EntryMeta, MapEntry, plain_config
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION, MAP_KIND
from vdna_pr_ros.maps.search import (
    as_descriptor_matrix, exact_knn, fit_pca, KINDS, PROJECTIONS, random_projection, SearchIndex,
    STORAGES)

__all__ = [
    'EntryMeta', 'KINDS', 'MAP_FORMAT_VERSION', 'MAP_KIND', 'MapDatabase', 'MapEntry',
    'PROJECTIONS', 'STORAGES', 'SearchIndex', 'as_descriptor_matrix', 'exact_knn', 'fit_pca',
    'plain_config', 'random_projection',
]
