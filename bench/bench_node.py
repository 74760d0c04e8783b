"""
Benchmark the live node: rates, latency, stage costs, 10k-entry map, default vs reference.

Issues 'The ROS 2 node' and 'Keep up with the camera': the default pipeline is measured beside
the reference per-frame path in the same run.

With the shared MobileNetV2 and the Gardens Point bags:

1. ``vdna-pr-map`` builds the day_right map; it is grown to ``--entries`` entries with
   synthetic descriptors of the real size (the real entries stay, so the scores stay real);
2. the node runs as a separate process with that map, once per ``--variants`` entry:
   ``default`` (the shipped configuration: incremental window, backbone and window/search on
   two threads, normalisation, sequence matching, geometric verification), ``reference`` (the
   same with the dense-count window on one thread: the node before the fast path),
   ``verify-off`` (default without verification), ``backbone-2-threads`` (default with the
   backbone on two CPU threads instead of all but one), ``verify-all-candidates`` (default
   with the verification of before its per-window cost work: every ``verify.top_k``
   candidate tried, the newest frame described on the verifier thread), ``no-prefetch``
   (default with the newest frame described on the verifier thread), ``no-localise``
   (default without ``verify.localise_radius``), ``newest-first`` (default with every
   path's claims tried newest first, ``verify.centre_first`` off), ``fast-20`` (default on
   a map whose ORB features were found at OpenCV's FAST threshold 20, which the node then
   uses too);
3. the day_left bag (CompressedImage) is replayed over DDS at each ``--rates`` value,
   ``--frames`` frames per rate (the 200-frame bag cycled), restamped at publication so that
   "stamp -> candidates received" is the true end-to-end latency;
4. per rate: frames the node dropped, processed rate, end-to-end latency p50/p95, the
   per-stage medians the node reports in each candidates document (and the verification's
   95th percentile), and the 1-minute load
   average before and after. The highest rate with at most 1 % dropped frames is the sustained
   rate; the VDNA stages' share (binning + window + descriptor + normalise + search, the
   search including sequence scoring) of the backbone is measured in the same run.

Run it with nothing else on the machine: the load average is reported next to the figures.

Usage: python bench/bench_node.py [--shared ../shared] [--entries 10000]
       [--rates 10 20 25 30] [--frames 300] [--variants default reference ...]
       [--out bench/results/node.md]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import signal
import sys
import tempfile
import time

from _common import REPO, RESULTS, SHARED
import numpy as np


from vdna_pr_ros.cli import map as map_cli  # noqa: E402
from vdna_pr_ros.maps.map_db import MapDatabase  # noqa: E402
from vdna_pr_ros.ros import launcher, replay  # noqa: E402
from vdna_pr_ros.ros.candidates import SCHEMA_VERSION  # noqa: E402

STAGES = ('decode', 'queue', 'backbone', 'binning', 'handoff', 'window', 'descriptor',
          'normalise', 'search', 'add', 'verify_wait', 'verify', 'total')
VDNA_STAGES = ('binning', 'window', 'descriptor', 'normalise', 'search')
#: Node parameter overrides per benchmarked variant.
VARIANTS = {
    'default': {},
    'reference': {'node.incremental_window': False, 'node.pipeline_threads': 1},
    'backbone-2-threads': {'backbone.threads': 2},
    'verify-off': {'verify.enabled': False},
    # the verification before the per-window cost work: every top_k candidate tried, and the
    # newest frame's features extracted on the verifier thread
    'verify-all-candidates': {'verify.stop_at_verified': False, 'verify.prefetch': False},
    'no-prefetch': {'verify.prefetch': False},  # default with the newest frame described late
    'no-localise': {'verify.localise_radius': 0},  # the claimed pair joins the loop closure
    'newest-first': {'verify.centre_first': False},  # off-speed paths' claims newest first
    'fast-20': {},  # ORB at OpenCV's FAST threshold: its map is made so (MAP_VARIANTS)
}
#: Variants whose map is made with other settings (the node adopts a map's feature settings).
MAP_VARIANTS = {'fast-20': 'verify:\n  fast_threshold: 20\n'}
#: Stages whose 95th percentile is reported too (the verification target is a p95).
P95_STAGES = ('verify',)


def grow_map(db: MapDatabase, entries: int, seed: int = 0) -> MapDatabase:
    """Return the map plus synthetic entries (real descriptors plus noise), ``entries`` in all."""
    extra = entries - len(db)
    if extra <= 0:
        return db
    rng = np.random.default_rng(seed)
    real = np.asarray(db.descriptors)
    scale = float(real.std(axis=0).mean())
    out = MapDatabase(db.dim, db.seq_len, db.descriptor_config,
                      notes=f'{len(db)} real + {extra} synthetic entries (benchmark)')
    out.extend(real, db.stamps_ns, frame_indices=db.frame_indices, source='real')
    stamps = np.asarray(db.stamps_ns)[:1] - 10**12  # far in the past: never "recent"
    for start in range(0, extra, 1000):
        n = min(1000, extra - start)
        base = real[rng.integers(0, len(real), n)]
        desc = base + rng.normal(0, scale, base.shape).astype(np.float32)
        out.extend(desc, np.repeat(stamps, n, axis=0), source='synthetic')
    if db.local_features is not None:
        store = db.local_features
        out.attach_local_features(store.info, {i: store.get(i) for i in range(len(db))})
    return out


def run_rate(client, msgs, rate: float) -> dict:
    """Replay ``msgs`` at ``rate`` (restamped) and measure what the node did."""
    before = len(client.docs)
    load_before = os.getloadavg()[0]
    diag0 = dict(client.diagnostics[-1]) if client.diagnostics else {}
    sent = {}
    took = client.play(msgs, rate, restamp=True, on_sent=lambda i, s: sent.setdefault(s, i))
    client.wait_quiet(3.0, timeout=60)
    time.sleep(1.5)
    diag = client.diagnostics[-1]
    pairs = [(d, t) for d, t in zip(client.docs[before:], client.arrivals[before:])
             if d['header']['stamp_ns'] in sent]
    docs = [d for d, _ in pairs]
    arrivals = np.array([t for _, t in pairs])
    stamps = np.array([d['header']['stamp_ns'] for d in docs]) / 1e9
    e2e = (arrivals - stamps) * 1e3
    dropped = int(diag.get('dropped_frames', 0)) - int(diag0.get('dropped_frames', 0))
    stages = {s: float(np.median([d['latency_ms'].get(s, 0.0) for d in docs])) for s in STAGES}
    p95 = {s: float(np.percentile([d['latency_ms'].get(s, 0.0) for d in docs], 95))
           for s in P95_STAGES}
    return {'rate_hz': rate, 'sent': len(msgs), 'input_hz': len(msgs) / took,
            'windows': len(docs), 'dropped': dropped, 'dropped_pct': 100 * dropped / len(msgs),
            'processed_hz': (len(msgs) - dropped) / took,
            'e2e_p50_ms': float(np.percentile(e2e, 50)),
            'e2e_p95_ms': float(np.percentile(e2e, 95)), 'stages_ms': stages,
            'stages_p95_ms': p95,
            'schema_ok': all(d['schema_version'] == SCHEMA_VERSION for d in docs),
            'load_before': load_before, 'load_after': os.getloadavg()[0]}


def table(rows: list[dict], entries: int) -> str:
    """Markdown report."""
    head = ('| variant | input Hz | dropped | processed Hz | e2e p50 ms | e2e p95 ms | load | '
            + ' | '.join(STAGES) + ' | ' + ' | '.join(f'{s} p95' for s in P95_STAGES) + ' |')
    lines = [f'Map: {entries} entries, {rows[0]["sent"]} frames per rate. Per-stage columns '
             'are medians in ms over the windows (`p95`: their 95th percentile); load is the '
             '1-minute load average before / after the rate.',
             '', head, '|' + '---|' * (7 + len(STAGES) + len(P95_STAGES))]
    for r in rows:
        lines.append(f'| {r["variant"]} | {r["input_hz"]:.1f} | '
                     f'{r["dropped"]} ({r["dropped_pct"]:.1f} %) | '
                     f'{r["processed_hz"]:.1f} | {r["e2e_p50_ms"]:.0f} | {r["e2e_p95_ms"]:.0f} | '
                     f'{r["load_before"]:.1f} / {r["load_after"]:.1f} | '
                     + ' | '.join(f'{r["stages_ms"][s]:.1f}' for s in STAGES) + ' | '
                     + ' | '.join(f'{r["stages_p95_ms"][s]:.1f}' for s in P95_STAGES) + ' |')
    lines.append('')
    for variant in dict.fromkeys(r['variant'] for r in rows):
        lines.append(summary([r for r in rows if r['variant'] == variant], variant))
    return '\n'.join(lines)


def summary(rows: list[dict], variant: str) -> str:
    """Sustained rate, saturated throughput and the VDNA stages' share of the backbone."""
    ok = [r for r in rows if r['dropped_pct'] <= 1.0]
    best = max(ok, key=lambda r: r['rate_hz']) if ok else None
    top = max(rows, key=lambda r: r['rate_hz'])
    ref = best or rows[0]
    vdna = sum(ref['stages_ms'][s] for s in VDNA_STAGES)
    backbone = ref['stages_ms']['backbone']
    return (f'- {variant}: highest sustained input rate (<= 1 % dropped): '
            + (f'{best["input_hz"]:.1f} Hz' if best else 'none')
            + f'; processed {top["processed_hz"]:.1f} Hz at {top["input_hz"]:.1f} Hz input; '
            f'{" + ".join(VDNA_STAGES)} = {vdna:.1f} ms = {100 * vdna / backbone:.0f} % of the '
            f'backbone ({backbone:.1f} ms) at {ref["input_hz"]:.1f} Hz')


def run_node(args, big: Path, queries, work: Path, variant: str, domain: int) -> list[dict]:
    """Start the node on ``big`` with ``variant``'s parameters and run every rate."""
    overrides = {'node.map_path': str(big), 'node.image_topic': queries.topic,
                 'node.image_transport': 'compressed', 'node.qos': 'reliable',
                 'node.top_k': 10, 'node.diagnostics_period': 0.5, **VARIANTS[variant]}
    proc = launcher.start_node(launcher.node_command(None, overrides), domain,
                               work / f'node-{variant}.log', cwd=REPO)
    client = replay.LiveClient(queries.topic, 'compressed', domain_id=domain,
                               name='bench_node')
    cycle = -(-args.frames // len(queries.messages))
    msgs = (list(queries.messages) * cycle)[:args.frames]  # the bag cycled, restamped
    rows = []
    try:
        client.wait_for_node(proc, timeout=600)
        client.play(queries.messages[:10], 2.0, restamp=True)  # warm-up
        client.wait_quiet(2.0, timeout=30)
        for rate in args.rates:
            row = {'variant': variant, **run_rate(client, msgs, rate)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            time.sleep(2.5)  # a gap: the next run starts a fresh window
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(60)
        client.close()
    return rows


def shared_inputs(shared: Path) -> tuple[Path, Path, Path] | None:
    """Return the shared MobileNetV2 and the day_right / day_left bags, or None (printed)."""
    model = shared / 'models' / 'mobilenet_v2_1.0_224.onnx'
    right = shared / 'data' / 'bags' / 'gardens_point_day_right'
    left = shared / 'data' / 'bags' / 'gardens_point_day_left'
    if not model.is_file() or not right.is_dir():
        print(f'ERROR: needs the shared MobileNetV2 and bags under {shared}', file=sys.stderr)
        return None
    return model, right, left


def benchmark_map(work: Path, model: Path, right: Path, entries: int, bins: int = 500,
                  config: tuple[str, Path] | None = None) -> Path:
    """
    Build (once) the day_right map and its copy grown to ``entries``; return the latter.

    ``config``: (tag, YAML file) given to ``vdna-pr-map --config`` (e.g. other local-feature
    settings), the maps named with the tag.
    """
    work.mkdir(parents=True, exist_ok=True)
    tag = ('' if bins == 500 else f'_b{bins}') + (f'_{config[0]}' if config else '')
    real_map, big = work / f'map{tag}.pt', work / f'map_{entries}{tag}.pt'
    if not real_map.exists():
        extra = ['--config', str(config[1])] if config else []
        map_cli.main(['--map-source', str(right), '--backbone', f'onnx:{model}', '--seq-len',
                      '5', '--bins', str(bins), '--out', str(real_map), *extra])
    if not big.exists():
        grow_map(MapDatabase.load(real_map), entries).save(big)
    return big


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--entries', type=int, default=10_000, help='map size to benchmark')
    p.add_argument('--rates', type=float, nargs='+', default=[10, 20, 25, 30])
    p.add_argument('--frames', type=int, default=300,
                   help='frames replayed per rate (the 200-frame bag cycled)')
    p.add_argument('--domain-id', type=int, default=77)
    p.add_argument('--workdir', help='keep maps and logs here')
    p.add_argument('--variants', nargs='+', default=list(VARIANTS),
                   choices=tuple(VARIANTS), help='node configurations, run one after another')
    p.add_argument('--out', default=str(RESULTS / 'node.md'))
    args = p.parse_args(argv)
    inputs = shared_inputs(Path(args.shared))
    if inputs is None:
        return 1
    model, right, left = inputs
    work = Path(args.workdir or tempfile.mkdtemp(prefix='bench-node-'))
    big = benchmark_map(work, model, right, args.entries)
    queries = replay.read_bag_images(left)
    for key, value in launcher.LOCAL_DDS.items():
        os.environ[key] = value
    rows = []
    for i, variant in enumerate(args.variants):
        uses = big
        if variant in MAP_VARIANTS:
            settings = work / f'{variant}.yaml'
            settings.write_text('/**:\n  ros__parameters:\n' + ''.join(
                f'    {line}\n' for line in MAP_VARIANTS[variant].splitlines()))
            uses = benchmark_map(work, model, right, args.entries, config=(variant, settings))
        rows += run_node(args, uses, queries, work, variant, args.domain_id + i)
    report = table(rows, args.entries)
    print(report)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(
        '# vpr_node benchmark (bench/bench_node.py)\n\n' + report + '\n\n```json\n'
        + json.dumps(rows, indent=1) + '\n```\n')
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
