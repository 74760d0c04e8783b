"""CLI options of the matching stage (the ``matching`` config section), shared by the tools."""

from __future__ import annotations

import argparse

from vdna_pr_ros.cli.schema_options import (
    add_schema_options, apply_schema_options, schema_options)
from vdna_pr_ros.config import Config

#: One option per field of the ``matching`` section (``--sequence-length``, ...).
OPTIONS = schema_options('matching')


def add_matching_options(parser: argparse.ArgumentParser) -> None:
    """Add the ``matching`` section's options (they override the YAML file)."""
    group = parser.add_argument_group('matching: normalisation, sequence, acceptance')
    add_schema_options(group, OPTIONS)
    group.add_argument('--plain', action='store_true', help='no normalisation, no sequence '
                       'matching (D = 1): the single-window ranking')


def apply_matching_options(args: argparse.Namespace, cfg: Config) -> Config:
    """Write the given matching options into ``cfg.matching``; return ``cfg``."""
    if getattr(args, 'plain', False):
        cfg.matching.normalisation, cfg.matching.sequence_length = 'none', 1
    return apply_schema_options(args, cfg, OPTIONS)
