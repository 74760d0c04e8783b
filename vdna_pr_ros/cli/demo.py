"""
``vdna-pr-demo``: the whole pipeline live — map a traverse, replay another into the node.

1. ``vdna-pr-map`` builds a map from the reference traverse (domain calibration on it);
2. the node starts as a separate process (``lib/vdna_pr_ros/vpr_node`` when the package is
   installed in an ament prefix, else ``python -m vdna_pr_ros.ros.vpr_node``);
3. the query traverse is published over DDS at a controlled rate, the candidates are printed
   as they arrive, and the Recall@N of the live run is computed against the ground truth.

Your own data: ``--map-source`` and ``--query-source`` (bags or image folders, with the source
options of the other tools) and optionally the ground-truth options of ``vdna-pr-eval``, for
a live recall. Otherwise, with the project's ``../shared`` folder the traverses are the
Gardens Point day_right (map, raw ``Image`` .db3) and day_left (queries, ``CompressedImage``
.mcap) bags and the backbone is the shared MobileNetV2. Elsewhere the demo writes a synthetic
two-traverse route as the same kinds of bags and uses DINOv2 when its weights are available,
else a tiny random backbone whose numbers say nothing about accuracy (it is labelled as such).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path
import shutil
import signal
import sys
import tempfile
import time
from typing import Any

import cv2
import numpy as np

from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.cli.common import add_source_options
from vdna_pr_ros.config import BackboneConfig, DescriptorConfig
from vdna_pr_ros.errors import BackboneError, ConfigError, VdnaPrError
from vdna_pr_ros.evaluation.evaluate import GroundTruthSpec
from vdna_pr_ros.io.bag_writer import write_image_bag
from vdna_pr_ros.io.bagio import bag_paths
from vdna_pr_ros.pipeline.traverse import CALIBRATION_MIN_FRAMES, require_window, SourceSpec

REPO = Path(__file__).resolve().parents[2]
MOBILENET = Path('models') / 'mobilenet_v2_1.0_224.onnx'
DAY_RIGHT = Path('data') / 'bags' / 'gardens_point_day_right'
DAY_LEFT = Path('data') / 'bags' / 'gardens_point_day_left'
#: First stamp given to the images of a query folder that has none (1600000000 s).
FOLDER_T0 = 1_600_000_000 * 10**9
RANDOM_LABEL = ('TINY RANDOM BACKBONE (no shared data, no DINOv2 weights): the pipeline is '
                'real, the recall numbers mean nothing about accuracy')


def find_shared(explicit: str | None) -> Path | None:
    """Find the shared data folder: --shared, $VDNA_PR_SHARED, or ../shared."""
    for candidate in (explicit, os.environ.get('VDNA_PR_SHARED'), REPO.parent / 'shared',
                      Path.cwd().parent / 'shared'):
        if candidate and (Path(candidate) / DAY_RIGHT).is_dir() \
                and (Path(candidate) / MOBILENET).is_file():
            return Path(candidate)
    if explicit:
        raise ConfigError(f'--shared {explicit!r} has no {DAY_RIGHT} and {MOBILENET}')
    return None


# -- synthetic route ------------------------------------------------------------------------
def _world(length: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Paint a long panorama of shapes on a smooth background: distinct, repeatable places."""
    coarse = rng.integers(40, 215, (4, length // 64 + 2, 3)).astype(np.uint8)
    world = cv2.resize(coarse, (length, height), interpolation=cv2.INTER_CUBIC)
    for _ in range(length // 12):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, length)), int(rng.integers(0, height))
        size = int(rng.integers(6, height // 3))
        if rng.random() < 0.5:
            cv2.rectangle(world, (x, y), (x + size, y + size // 2), colour, -1)
        else:
            cv2.circle(world, (x, y), size // 2, colour, -1)
    return world


def synthetic_route(n: int = 120, width: int = 320, height: int = 180, step: int = 12,
                    seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two traverses of one route: frame i of both shows place i (other light, noise, offset)."""
    rng = np.random.default_rng(seed)
    world = _world(n * step + width + 16, height, rng)
    first, second = [], []
    for i in range(n):
        x = i * step + 8
        first.append(np.ascontiguousarray(world[:, x:x + width]))
        dx = int(rng.integers(-3, 4))
        view = world[:, x + dx:x + dx + width].astype(np.float32) * 0.8 + 20
        view += rng.normal(0, 6, view.shape)
        second.append(np.clip(view, 0, 255).astype(np.uint8))
    return first, second


def write_synthetic_bags(folder: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    """Write the route as a raw-Image .db3 map bag and a CompressedImage .mcap query bag."""
    first, second = synthetic_route(n, seed=seed)
    t0, period = 1_600_000_000 * 10**9, 250_000_000
    poses = [(t0 + i * period, (float(i), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)) for i in range(n)]
    map_bag, query_bag = folder / 'synthetic_map', folder / 'synthetic_query'
    write_image_bag(map_bag, ((t0 + i * period, f) for i, f in enumerate(first)),
                    storage='sqlite3', poses=poses, overwrite=True)
    write_image_bag(query_bag, ((t0 + i * period, f) for i, f in enumerate(second)),
                    compressed=True, storage='mcap', poses=poses, overwrite=True)
    return map_bag, query_bag


def pick_synthetic_backbone(dinov2: str | None) -> tuple[str, str]:
    """``(backbone spec, label)``: DINOv2 when its weights load, else the tiny random CNN."""
    from vdna_pr_ros.backbones import build_backbone
    for weights in [w for w in (dinov2, os.environ.get('VDNA_PR_DINOV2'),
                                'facebook/dinov2-base') if w]:
        try:
            build_backbone(BackboneConfig(kind='dinov2', weights=weights))
        except (BackboneError, ConfigError, OSError) as err:
            print(f'DINOv2 weights {weights!r} not usable here ({err})', file=sys.stderr)
            continue
        return f'dinov2:{weights}', f'DINOv2 ViT-B/14 ({weights})'
    return 'tiny-random', RANDOM_LABEL


# -- the run --------------------------------------------------------------------------------
def node_executable() -> str | None:
    """``<prefix>/lib/vdna_pr_ros/vpr_node`` when the package is installed in an ament prefix."""
    try:
        from ament_index_python.packages import get_package_prefix, PackageNotFoundError
    except ImportError:
        return None
    try:
        exe = Path(get_package_prefix('vdna_pr_ros')) / 'lib' / 'vdna_pr_ros' / 'vpr_node'
    except (PackageNotFoundError, ValueError, OSError):  # OSError: no AMENT_PREFIX_PATH
        return None
    return str(exe) if exe.is_file() and os.access(exe, os.X_OK) else None


def params_file() -> Path | None:
    """``config/vpr_node.yaml`` of the installed package, else of this source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        share = Path(get_package_share_directory('vdna_pr_ros'))
    except (ImportError, LookupError, ValueError, OSError):
        share = REPO
    for folder in (share, REPO):
        if (folder / 'config' / 'vpr_node.yaml').is_file():
            return folder / 'config' / 'vpr_node.yaml'
    return None


def source_argv(prefix: str, spec: SourceSpec) -> list[str]:
    """Return the ``--<prefix>-*`` options that reproduce ``spec`` (for ``vdna-pr-map``)."""
    argv = [f'--{prefix}-source', str(spec.path)]
    for option, value, unset in (
            ('topic', spec.topic, None), ('start', spec.start_s, None),
            ('stop', spec.stop_s, None), ('every-n', spec.every_n, 1),
            ('every-seconds', spec.every_seconds, 0.0), ('every-metres', spec.every_metres, 0.0),
            ('poses', spec.poses, None), ('pose-topic', spec.pose_topic, None),
            ('period', spec.period_s, 0.0), ('stamps', spec.stamps, None)):
        if value != unset:
            argv += [f'--{prefix}-{option}', str(value)]
    if spec.calibration_min_frames != CALIBRATION_MIN_FRAMES:
        argv += ['--min-calibration-frames', str(spec.calibration_min_frames)]
    return argv


def build_map(map_spec: SourceSpec, backbone: str, out: Path, seq_len: int,
              method: str) -> None:
    """Run ``vdna-pr-map`` (in this process) on the reference traverse."""
    argv = source_argv('map', map_spec) + ['--backbone', backbone, '--seq-len', str(seq_len),
                                           '--method', method, '--out', str(out)]
    print(f'$ vdna-pr-map {" ".join(argv)}', flush=True)
    if map_cli.main(argv) != 0:
        raise VdnaPrError('vdna-pr-map failed (see above)')


def parser() -> argparse.ArgumentParser:
    """Command-line options."""
    p = argparse.ArgumentParser(prog='vdna-pr-demo', description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--shared', help="the project's shared folder (default: ../shared)")
    p.add_argument('--synthetic', action='store_true', help='use the synthetic route even '
                   'when the shared data is there')
    p.add_argument('--frames', type=int, default=120, help='synthetic route length')
    p.add_argument('--backbone', help='backbone spec (default: MobileNetV2 with shared data, '
                   'else DINOv2 if available, else tiny-random)')
    p.add_argument('--dinov2', help='DINOv2 weights (HF folder, hub id in the cache, or .pth)')
    p.add_argument('--method', default=DescriptorConfig().method,
                   help='descriptor method (default %(default)s; vdna-pr uses the shipped '
                   'encoder, or vdna-quantile for a backbone it does not fit)')
    p.add_argument('--seq-len', type=int, default=5, help='frames per window L')
    p.add_argument('--rate', type=float, help='replay rate in Hz (default: 4, the rate of the '
                   'bags; 8 for the tiny backbone; 1 for DINOv2)')
    p.add_argument('--top-k', type=int, default=10, help='candidates per query')
    # your own data (instead of the shared or synthetic route): bags or image folders
    add_source_options(p, 'map', 'your map (reference traverse)')
    add_source_options(p, 'query', 'your queries (replayed into the node)')
    p.add_argument('--min-calibration-frames', type=int, default=None,
                   help='fewest images the map calibration may use (default 5)')
    gt = p.add_argument_group('ground truth of the live recall (as vdna-pr-eval; one of)')
    gt.add_argument('--tolerance-frames', '--tolerance', dest='tolerance', type=int,
                    help='map frame j is a positive of query frame i when |i - j| <= this '
                    '(default 2 on the shared or synthetic route; none on your data)')
    gt.add_argument('--radius-m', type=float, help='positives within this many metres (poses '
                    'of both sources)')
    gt.add_argument('--gt-npy', help='VPR-Bench ground_truth_new.npy (query x map frames)')
    gt.add_argument('--gt-csv', help='CSV with query_index,map_index columns (frames)')
    p.add_argument('--accept-distance', type=float, default=0.0,
                   help='node.accept_distance, an extra single-window distance gate (default 0: '
                   "off; acceptance uses the sequence score, the ratio test and the map's "
                   'calibrated threshold)')
    p.add_argument('--threshold-from', help='a map whose calibrated acceptance threshold '
                   '(vdna-pr-eval --target-precision --write-threshold) is copied into the '
                   "demo's map")
    p.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 42)),
                   help='ROS_DOMAIN_ID for the node and the replay (default $ROS_DOMAIN_ID/42)')
    p.add_argument('--workdir', help='keep the map, bags and logs here (default: temporary)')
    p.add_argument('--json', help="write the live run's summary to this JSON file")
    p.add_argument('--quiet', action='store_true', help='do not print every candidate')
    p.add_argument('--in-order', action='store_true', help="run the node's runner in this "
                   'process, frame by frame, without DDS (deterministic: nothing dropped, '
                   'verification without a time budget)')
    return p


def _own_plan(args: argparse.Namespace) -> dict:
    """Return the plan for the user's own map and query sources."""
    from vdna_pr_ros.cli.common import source_from_args
    map_spec, query_spec = source_from_args(args, 'map'), source_from_args(args, 'query')
    if map_spec is None or query_spec is None:
        raise ConfigError('give both --map-source and --query-source (your own data), or '
                          'neither (the shared or synthetic route)')
    shared = None if args.synthetic else find_shared(args.shared)
    backbone = args.backbone or (f'onnx:{shared / MOBILENET}' if shared else 'tiny-random')
    label = backbone if backbone != 'tiny-random' or args.backbone else RANDOM_LABEL
    return {'map_spec': map_spec, 'query_spec': query_spec, 'backbone': backbone,
            'rate': args.rate or 4.0, 'own': True,
            'label': f'{map_spec.path} (map) vs {query_spec.path} (queries), {label}'}


def prepare(args: argparse.Namespace, work: Path) -> dict:
    """Choose data and backbone; return the run's plan."""
    if args.map_source or args.query_source:
        return _own_plan(args)
    if args.tolerance is None:
        args.tolerance = 2
    shared = None if args.synthetic else find_shared(args.shared)
    if shared is not None:
        backbone = args.backbone or f'onnx:{shared / MOBILENET}'
        return {'map_spec': SourceSpec(str(shared / DAY_RIGHT)),
                'query_spec': SourceSpec(str(shared / DAY_LEFT)),
                'backbone': backbone, 'rate': args.rate or 4.0,
                'label': f'Gardens Point day_right (map) vs day_left (queries), {backbone}'}
    print(f'no shared data: writing a synthetic {args.frames}-frame two-traverse route as bags',
          flush=True)
    map_bag, query_bag = write_synthetic_bags(work, args.frames)
    backbone, label = (args.backbone, args.backbone) if args.backbone else \
        pick_synthetic_backbone(args.dinov2)
    default_rate = 8.0 if backbone == 'tiny-random' else 1.0
    return {'map_spec': SourceSpec(str(map_bag)), 'query_spec': SourceSpec(str(query_bag)),
            'backbone': backbone, 'rate': args.rate or default_rate,
            'label': f'synthetic route, {label}'}


def check_replayable(spec: SourceSpec) -> None:
    """Refuse frame selection on a query bag, which is replayed as recorded."""
    if bag_paths(spec.path) is None:
        return
    selected = {'start': spec.start_s, 'stop': spec.stop_s, 'every-n': spec.every_n != 1,
                'every-seconds': spec.every_seconds, 'every-metres': spec.every_metres}
    if any(selected.values()):
        raise ConfigError(f'--query-{next(k for k, v in selected.items() if v)}: a query bag '
                          f'is replayed as recorded (every message of its image topic); '
                          f'select frames on the map, or pass an image folder')


def load_queries(spec: SourceSpec, rate_hz: float) -> tuple[Any, list[str]]:
    """
    Return the query messages (a bag's as recorded; a folder's as rgb8 Images) and names.

    Folder images keep their stamps when they have real ones (period, rate or stamps), else
    they are stamped at the replay rate, so the node sees a steady camera.
    """
    from vdna_pr_ros.ros import messages, replay
    if bag_paths(spec.path) is not None:
        queries = replay.read_bag_images(spec.path, spec.topic)
        return queries, [f'{queries.topic}#{n}' for n in range(len(queries.messages))]
    source = spec.open_frames()
    msgs, stamps, names = [], [], []
    restamp = not source.has_stamps
    for i, frame in enumerate(source):
        stamp = FOLDER_T0 + int(round(i * 1e9 / rate_hz)) if restamp else frame.stamp_ns
        msgs.append(messages.rgb_to_image(frame.rgb, stamp, 'camera'))
        stamps.append(stamp)
        names.append(frame.name)
    if not msgs:
        raise ConfigError(f'query folder {spec.path!r} yields no decodable images')
    return replay.BagImages('/camera/image_raw', 'sensor_msgs/msg/Image', msgs, stamps,
                            list(stamps)), names


def frame_ground_truth(args: argparse.Namespace, plan: dict, db: Any, queries: Any,
                       names: list[str]) -> tuple[Any, str]:
    """Return frame-level ground truth (replayed query x map frames) and its description."""
    from vdna_pr_ros.evaluation import gt_from_positions
    spec = GroundTruthSpec(args.tolerance, args.radius_m, args.gt_npy, args.gt_csv)
    n_map = int(np.asarray(db.frame_indices).max()) + 1
    if args.radius_m is None:
        if args.tolerance is None and not (args.gt_npy or args.gt_csv):
            return None, ''
        return spec.frame_gt_counts(n_map, len(queries.messages)), spec.describe()
    map_track = plan['map_spec'].open_frames().poses
    query_track = plan['query_spec'].open_frames().poses
    if map_track is None or query_track is None:
        raise ConfigError('--radius-m needs poses for both sources (--map-poses/--query-poses '
                          'CSVs, or pose topics in the bags)')
    frames = np.asarray(db.frame_indices).reshape(-1)
    map_xy = np.full((n_map, 3), np.nan)
    map_xy[frames] = map_track.positions(np.asarray(db.stamps_ns).reshape(-1),
                                         np.asarray(db.frame_names).reshape(-1))
    query_xy = query_track.positions(np.asarray(queries.stamps_ns), names)
    return (gt_from_positions(query_xy[:, :2], map_xy[:, :2], args.radius_m, report=False),
            spec.describe())


def command(args: argparse.Namespace, work: Path) -> int:
    """Map, start the node, replay, report."""
    from vdna_pr_ros.maps.map_db import MapDatabase
    from vdna_pr_ros.ros import launcher, replay
    plan = prepare(args, work)
    print(f'== {plan["label"]}', flush=True)
    map_path = work / 'map.pt'
    if args.min_calibration_frames is not None:
        plan['map_spec'].calibration_min_frames = args.min_calibration_frames
    check_replayable(plan['query_spec'])
    require_window(plan['query_spec'], args.seq_len, 'query source')
    build_map(plan['map_spec'], plan['backbone'], map_path, args.seq_len, args.method)
    db = MapDatabase.load(map_path)
    if args.threshold_from:
        db.acceptance = dict(MapDatabase.load(args.threshold_from).acceptance)
        db.save(map_path)
        print(f'acceptance threshold from {args.threshold_from}: {db.acceptance}', flush=True)
    accept = args.accept_distance
    queries, names = load_queries(plan['query_spec'], plan['rate'])
    plan['frame_gt'], plan['ground_truth'] = frame_ground_truth(args, plan, db, queries, names)
    overrides = {'node.map_path': str(map_path), 'node.image_topic': queries.topic,
                 'node.image_transport': queries.transport, 'node.qos': 'reliable',
                 'node.top_k': args.top_k, 'node.accept_distance': accept}
    if args.in_order:
        return _run_in_order(args, plan, db, queries, overrides)
    exe = node_executable()
    cmd = launcher.node_command(params_file(), overrides, exe)
    print(f'$ {" ".join(cmd)}', flush=True)
    log_path = work / 'vpr_node.log'
    proc = launcher.start_node(cmd, args.domain_id, log_path)
    for key, value in launcher.LOCAL_DDS.items():
        os.environ.setdefault(key, value)
    client = replay.LiveClient(queries.topic, queries.transport, domain_id=args.domain_id,
                               name='vdna_pr_demo')
    try:
        return _run_live(args, plan, db, queries, client, proc, log_path, accept)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except Exception:  # noqa: BLE001 - never leave the node behind
                proc.kill()
        client.close()


def _run_live(args, plan, db, queries, client, proc, log_path, accept) -> int:
    from vdna_pr_ros.evaluation import live
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    map_frames = np.asarray(db.frame_indices)  # every frame of each entry (window GT)
    print(f'waiting for the node (log: {log_path}) ...', flush=True)
    client.wait_for_node(proc, timeout=300)
    frame_gt = plan.get('frame_gt')
    if not args.quiet:
        client.on_candidates = lambda doc: print(
            live.describe_doc(doc, frame_of, map_frames, args.tolerance, frame_gt),
            flush=True)
    print(f'replaying {len(queries.messages)} {queries.msgtype} messages from '
          f'{plan["query_spec"].path} at {plan["rate"]:g} Hz (accept_distance {accept:.4g}) '
          f'...', flush=True)
    took = client.play(queries.messages, plan['rate'])
    client.wait_quiet(3.0, timeout=60)
    time.sleep(1.5)  # one more /diagnostics message
    run = live.LiveRun(list(client.docs), len(client.invalid),
                       client.diagnostics[-1] if client.diagnostics else None,
                       len(queries.messages), plan['rate'], took)
    _report(args, plan, run, frame_of, map_frames)
    print(f'{len(client.closures)} loop closures arrived on ~/loop_closures '
          '(vdna_pr_msgs/LoopClosure)', flush=True)
    if proc.poll() is not None:
        print(f'the node exited early with code {proc.returncode}; see {log_path}',
              file=sys.stderr)
        return 1
    return 0 if run.docs else 1


def _report(args, plan: dict, run, frame_of: dict, map_frames: np.ndarray) -> None:
    """Print the run's summary (and write it to --json)."""
    from vdna_pr_ros.evaluation import live
    summary = live.summarise(run, frame_of, map_frames, args.tolerance, plan.get('frame_gt'),
                             plan.get('ground_truth', ''))
    print(live.format_summary(summary, plan['label']), flush=True)
    if args.json:
        doc = {**summary.to_dict(), 'label': plan['label'], 'backbone': plan['backbone']}
        Path(args.json).write_text(json.dumps(doc, indent=2))
        print(f'wrote {args.json}')


def _run_in_order(args, plan: dict, db, queries, overrides: dict) -> int:
    """
    Run the node's pipeline and runner in this process, in order, without DDS (--in-order).

    The same code path as the node's (parameters from config/vpr_node.yaml plus the demo's),
    every frame processed and verified before the next: what the live figures converge to
    when nothing is dropped.
    """
    from vdna_pr_ros.config import load_config
    from vdna_pr_ros.evaluation import live
    from vdna_pr_ros.pipeline.live import LivePipeline
    from vdna_pr_ros.pipeline.run_records import Frame
    from vdna_pr_ros.pipeline.runner import run_in_order
    from vdna_pr_ros.ros import candidates, messages, params
    cfg = params.config_from_values(overrides, load_config(params_file()))
    frame_of = {stamp: i for i, stamp in enumerate(queries.stamps_ns)}
    map_frames = np.asarray(db.frame_indices)
    docs: list[dict] = []

    def publish(out) -> None:
        docs.append(candidates.document_of(out))
        if not args.quiet:
            print(live.describe_doc(docs[-1], frame_of, map_frames, args.tolerance,
                                    plan.get('frame_gt')), flush=True)

    def frames():
        for msg in queries.messages:
            stamp = messages.time_to_ns(msg.header.stamp)
            yield Frame(messages.image_to_rgb(msg, f'{queries.topic} stamp {stamp}',
                                              cfg.node.max_image_pixels),
                        stamp, msg.header.frame_id)
    print(f'running {len(queries.messages)} {queries.msgtype} messages from '
          f'{plan["query_spec"].path} through the runner in order (no DDS) ...', flush=True)
    start = time.monotonic()
    status = run_in_order(LivePipeline(cfg), frames(), publish, logging.getLogger('vpr_node'))
    diagnostics = {k: str(v) for k, v in status.values().items()}
    run = live.LiveRun(docs, 0, diagnostics, len(queries.messages), 0.0,
                       time.monotonic() - start)
    _report(args, plan, run, frame_of, map_frames)
    return 0 if docs else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    from vdna_pr_ros.cli.common import check_outputs, run
    args = parser().parse_args(argv)

    def checked(work: Path) -> int:
        check_outputs(args, files=('json',), folders=())
        return command(args, work)
    if args.workdir:
        work = Path(args.workdir)
        work.mkdir(parents=True, exist_ok=True)
        return run(lambda: checked(work))
    work = Path(tempfile.mkdtemp(prefix='vdna-pr-demo-'))
    try:
        return run(lambda: checked(work))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    sys.exit(main())
