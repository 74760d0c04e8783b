"""What every CLI shares: config options, overrides, logging and the ERROR: convention."""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Callable

from vdna_pr_ros.artefacts import check_output_path
from vdna_pr_ros.cli.schema_options import (
    add_schema_options, apply_schema_options, option_names, schema_options)
from vdna_pr_ros.config import BackboneConfig, Config, load_config
from vdna_pr_ros.errors import ConfigError, VdnaPrError
from vdna_pr_ros.pipeline.traverse import SourceSpec
from vdna_pr_ros.signals import guard, RAISE


#: Options that set one field each of the sections that describe windows; ``--backbone``
#: (a ``kind:weights`` spec, two fields) is added beside them.
CONFIG_OPTIONS = schema_options(
    'backbone.arch', 'backbone.layers', 'backbone.image_size', 'backbone.batch_size',
    'backbone.threads', 'vdna.bins', 'vdna.seq_len', 'vdna.calibration', 'descriptor')
#: Options of the ``verify`` section; ``--intrinsics`` (four fields) is added beside them.
VERIFY_OPTIONS = schema_options(
    'verify.features', 'verify.max_features', 'verify.min_inliers', 'verify.top_k',
    'verify.window_pairs',
    flags={'verify.features': '--local-features', 'verify.top_k': '--verify-top-k'})


def add_config_options(parser: argparse.ArgumentParser) -> None:
    """Options mapping onto the config schema; given ones override the YAML file."""
    group = parser.add_argument_group('configuration (override --config)')
    group.add_argument('--config', help='YAML config file (sections of vdna_pr_ros.config)')
    group.add_argument('--backbone', help='backbone as kind:weights, e.g. '
                       'onnx:../shared/models/mobilenet_v2_1.0_224.onnx, '
                       'dinov2:facebook/dinov2-base, dinov2:dinov2_vitb14_pretrain.pth, '
                       'tiny-random (backbone.kind, backbone.weights)')
    add_schema_options(group, CONFIG_OPTIONS)
    group.add_argument('--min-calibration-frames', type=int, default=None,
                       help='fewest images a domain calibration may use (default 5; below 50 '
                       'a warning)')


def config_option_names() -> dict[str, str]:
    """``{section.field: option}`` of every field that :func:`add_config_options` sets."""
    return {'backbone.kind': '--backbone', 'backbone.weights': '--backbone',
            **option_names(CONFIG_OPTIONS)}


def config_from_args(args: argparse.Namespace) -> Config:
    """Load ``--config`` and apply every option that was given."""
    cfg = load_config(args.config)
    if args.backbone:
        spec = BackboneConfig.from_spec(args.backbone)
        cfg.backbone.kind, cfg.backbone.weights = spec.kind, spec.weights
    return apply_schema_options(args, cfg, CONFIG_OPTIONS)


def add_verify_options(parser: argparse.ArgumentParser) -> None:
    """Options of the ``verify`` section (local features, geometric verification)."""
    group = parser.add_argument_group('geometric verification (verify section)')
    add_schema_options(group, VERIFY_OPTIONS)
    group.add_argument('--intrinsics', help='fx,fy,cx,cy of the source images in pixels: '
                       'relative poses from the essential matrix (verify.fx, verify.fy, '
                       'verify.cx, verify.cy)')


def verify_from_args(args: argparse.Namespace, cfg: Config) -> None:
    """Apply the verification options given on the command line to ``cfg.verify``."""
    apply_schema_options(args, cfg, VERIFY_OPTIONS)
    if args.intrinsics:
        try:
            fx, fy, cx, cy = (float(v) for v in args.intrinsics.split(','))
        except ValueError:
            raise ConfigError(f'--intrinsics {args.intrinsics!r}: expected four numbers '
                              'fx,fy,cx,cy (pixels), e.g. 525,525,319.5,239.5') from None
        cfg.verify.fx, cfg.verify.fy, cfg.verify.cx, cfg.verify.cy = fx, fy, cx, cy


def add_source_options(parser: argparse.ArgumentParser, prefix: str, what: str) -> None:
    """``--<prefix>-source`` plus its topic and selection options."""
    group = parser.add_argument_group(f'{what} source')
    group.add_argument(f'--{prefix}-source', help=f'{what}: bag (.db3/.mcap/ROS 2 folder, '
                       'ROS 1 .bag) or image folder')
    group.add_argument(f'--{prefix}-topic', help='image topic (default: the only one)')
    group.add_argument(f'--{prefix}-start', type=float, help='seconds from the first frame')
    group.add_argument(f'--{prefix}-stop', type=float, help='seconds from the first frame')
    group.add_argument(f'--{prefix}-every-n', type=int, default=1, help='keep every N-th frame')
    group.add_argument(f'--{prefix}-every-seconds', type=float, default=0.0,
                       help='keep a frame every D seconds')
    group.add_argument(f'--{prefix}-every-metres', type=float, default=0.0,
                       help='keep a frame every D metres (needs poses)')
    group.add_argument(f'--{prefix}-poses', help='pose CSV or bag with Odometry/PoseStamped')
    group.add_argument(f'--{prefix}-pose-topic', help='pose topic in the bag')
    timing = group.add_mutually_exclusive_group()
    timing.add_argument(f'--{prefix}-period', type=float, help='image folders: seconds between '
                        'images (stamp = index * period)')
    timing.add_argument(f'--{prefix}-rate', type=float,
                        help='image folders: images per second (period = 1 / rate)')
    timing.add_argument(f'--{prefix}-stamps', help='image folders: CSV of stamps per image '
                        '(columns name or index, and stamp [s] or stamp_ns), or "names" to '
                        'read them from the file names (e.g. 1600000000.250000.png)')


def source_from_args(args: argparse.Namespace, prefix: str) -> SourceSpec | None:
    """Return the :class:`SourceSpec` given by ``--<prefix>-*`` options, or None."""
    get = lambda name: getattr(args, f'{prefix}_{name}', None)  # noqa: E731
    if not get('source'):
        return None
    period = get('period')
    if get('rate') is not None:
        if not get('rate') > 0:
            raise ConfigError(f'--{prefix}-rate must be > 0 images per second, got '
                              f'{get("rate")!r}')
        period = 1.0 / get('rate')
    spec = SourceSpec(get('source'), get('topic'), get('start'), get('stop'), get('every_n'),
                      get('every_seconds'), get('every_metres'), get('poses'), get('pose_topic'),
                      period or 0.0, get('stamps'))
    if getattr(args, 'min_calibration_frames', None) is not None:
        spec.calibration_min_frames = args.min_calibration_frames
    return spec


#: Output options of the tools: files, and folders (checked before any work starts).
OUTPUT_FILES = ('out', 'json')
OUTPUT_FOLDERS = ('plots', 'out_dir', 'cache_dir')


def check_outputs(args: argparse.Namespace, files: tuple[str, ...] = OUTPUT_FILES,
                  folders: tuple[str, ...] = OUTPUT_FOLDERS) -> None:
    """Fail with OutputError now when an output option names a place that cannot be written."""
    for names, folder in ((files, False), (folders, True)):
        for name in names:
            value = getattr(args, name, None)
            if value:
                check_output_path(value, '--' + name.replace('_', '-'), folder=folder)


def required_source(args: argparse.Namespace, prefix: str, what: str) -> SourceSpec:
    """Return the ``--<prefix>-source`` selection; a ConfigError names a missing one."""
    spec = source_from_args(args, prefix)
    if spec is None:
        raise ConfigError(f'--{prefix}-source is required: {what}')
    return spec


def run_main(build_parser: Callable[[], argparse.ArgumentParser],
             command: Callable[[argparse.Namespace], int], argv: list[str] | None) -> int:
    """Parse ``argv`` with ``build_parser()``, check its outputs, :func:`run` ``command``."""
    args = build_parser().parse_args(argv)

    def checked() -> int:
        check_outputs(args)
        return command(args)
    return run(checked)


def run(command: Callable[[], int], verbose: bool = False) -> int:
    """Call ``command``; print ``ERROR: ...`` and return 1 for the package's own errors."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    logging.getLogger('faiss.loader').setLevel(logging.WARNING)
    guard().phase = RAISE  # from here on Ctrl-C unwinds, so atomic writers clean up
    try:
        return command()
    except VdnaPrError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        return 130
