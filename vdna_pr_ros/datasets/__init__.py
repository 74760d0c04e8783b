"""Benchmark dataset adapters; each returns a :class:`PlaceDataset`."""

from vdna_pr_ros.datasets.base import IMAGE_SUFFIXES, list_images, natural_key, PlaceDataset
from vdna_pr_ros.datasets.msls import load_msls, MSLS_EVAL_RADIUS_M
from vdna_pr_ros.datasets.paired import (
    GARDENS_POINT_TOLERANCE, load_gardens_point, load_nordland, load_paired_by_index,
    load_paired_by_name, NORDLAND_TOLERANCE)
from vdna_pr_ros.datasets.robotcar import load_robotcar, read_ins_csv, ROBOTCAR_EVAL_RADIUS_M
from vdna_pr_ros.datasets.utm_names import (
    load_utm_folders, load_vg_benchmark, parse_utm_filename, UTM_EVAL_RADIUS_M)
from vdna_pr_ros.datasets.vprbench import load_vprbench, VPRBENCH_GT_NAME

__all__ = [
    'IMAGE_SUFFIXES', 'list_images', 'natural_key', 'PlaceDataset', 'load_msls',
    'MSLS_EVAL_RADIUS_M', 'GARDENS_POINT_TOLERANCE', 'load_gardens_point', 'load_nordland',
    'load_paired_by_index', 'load_paired_by_name', 'NORDLAND_TOLERANCE', 'load_robotcar',
    'read_ins_csv', 'ROBOTCAR_EVAL_RADIUS_M', 'load_utm_folders', 'load_vg_benchmark',
    'parse_utm_filename', 'UTM_EVAL_RADIUS_M', 'load_vprbench', 'VPRBENCH_GT_NAME',
]
