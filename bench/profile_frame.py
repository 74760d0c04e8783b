#!/usr/bin/env python3
"""
Per-frame stage profile of the node's pipeline, without ROS: reference vs incremental window.

The node's :class:`~vdna_pr_ros.pipeline.live.LivePipeline` (what ``vpr_node`` calls per frame)
on the shared Gardens Point map (``vdna-pr-map`` of day_right, grown to ``--entries`` entries
as in ``bench/bench_node.py``) and the day_left frames, once with the reference dense-count
window (``node.incremental_window`` false) and once with the incremental one, alternating
frame by frame so that both see the same machine load. One thread, verification off: this
is the cost of each stage, not the node's throughput (``bench/bench_node.py`` measures that).

Usage: python bench/profile_frame.py [--shared ../shared] [--entries 10000] [--frames 150]
       [--bins 500] [--workdir DIR] [--out bench/results/profile_frame.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
import sys
import time

import _common  # first: this checkout on sys.path, the environment

_common.passive_openmp()

from bench_node import benchmark_map, shared_inputs  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.config import Config  # noqa: E402
from vdna_pr_ros.pipeline.live import LivePipeline  # noqa: E402
from vdna_pr_ros.pipeline.streaming import StageTimer  # noqa: E402
from vdna_pr_ros.ros import messages, replay  # noqa: E402

STAGES = ('backbone', 'binning', 'window', 'descriptor', 'normalise', 'search', 'add')
#: Added stages: the faiss call inside 'search', and what 'search' and 'normalise' do besides
#: it (causal normalisation, sequence scoring, acceptance, candidate records).
EXTRA = ('faiss', 'matching')
VDNA = ('binning', 'window', 'descriptor', 'normalise', 'search')


def pipeline(map_path: Path, incremental: bool) -> LivePipeline:
    """Build the node's pipeline on ``map_path`` (one thread, no verification)."""
    cfg = Config()
    cfg = dataclasses.replace(
        cfg, node=dataclasses.replace(cfg.node, map_path=str(map_path),
                                      incremental_window=incremental, pipeline_threads=1),
        verify=dataclasses.replace(cfg.verify, enabled=False))
    live = LivePipeline(cfg)
    live.warm_up()
    search = live.map.search_arrays

    def timed_search(*args, **kwargs):
        start = time.perf_counter()
        try:
            return search(*args, **kwargs)
        finally:
            live.faiss_s = time.perf_counter() - start
    live.map.search_arrays = timed_search
    return live


def main(argv: list[str] | None = None) -> int:
    """Profile both paths and write the table."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--shared', default=str(_common.SHARED))
    p.add_argument('--entries', type=int, default=10_000)
    p.add_argument('--frames', type=int, default=150)
    p.add_argument('--bins', type=int, default=500, help='histogram bins of the map built')
    p.add_argument('--workdir', default='runs/profile_frame')
    p.add_argument('--out', default=str(_common.RESULTS / 'profile_frame.md'))
    args = p.parse_args(argv)
    inputs = shared_inputs(Path(args.shared))
    if inputs is None:
        return 1
    model, right, left = inputs
    big = benchmark_map(Path(args.workdir), model, right, args.entries, args.bins)
    bag = replay.read_bag_images(left)
    frames = [messages.image_to_rgb(m, f'{left} #{i}', 10**8)
              for i, m in enumerate(bag.messages)]
    paths = {'reference': pipeline(big, False), 'incremental': pipeline(big, True)}
    stages: dict[str, list[dict]] = {name: [] for name in paths}
    for i in tqdm(range(args.frames), desc='frames', unit='frame'):
        rgb, stamp = frames[i % len(frames)], 10**8 * i
        for name, live in paths.items():
            timer, live.faiss_s = StageTimer(), 0.0
            if live.process(rgb, stamp, None, timer) is not None:
                timer.stages['faiss'] = live.faiss_s
                timer.stages['matching'] = (timer.stages['normalise'] + timer.stages['search']
                                            - live.faiss_s)
                stages[name].append(timer.stages)
    load = os.getloadavg()[0]
    lines = [f'`python bench/profile_frame.py --entries {args.entries} --frames {args.frames} '
             f'--bins {args.bins}`: medians in ms over {len(stages["incremental"])} full '
             f'windows, map of {args.entries} entries, {args.bins} bins, one thread, load '
             f'average {load:.1f}.', '',
             '| path | ' + ' | '.join(STAGES) + ' | VDNA + search | share of backbone | '
             'faiss | matching p50 / p95 |',
             '|---|' + '---:|' * (len(STAGES) + 4)]
    for name, rows in stages.items():
        med = {s: 1e3 * float(np.median([r.get(s, 0.0) for r in rows]))
               for s in STAGES + EXTRA}
        vdna = sum(med[s] for s in VDNA)
        p95 = 1e3 * float(np.percentile([r['matching'] for r in rows], 95))
        lines.append(f'| {name} | ' + ' | '.join(f'{med[s]:.2f}' for s in STAGES)
                     + f' | {vdna:.2f} | {100 * vdna / med["backbone"]:.0f} % | '
                     f'{med["faiss"]:.2f} | {med["matching"]:.2f} / {p95:.2f} |')
    lines += ['', 'matching = normalise + search - faiss: the causal normalisation, sequence '
              'scoring, acceptance and candidate records.']
    report = '\n'.join(lines)
    print(report)
    Path(args.out).write_text('# Per-frame stage profile (bench/profile_frame.py)\n\n'
                              + report + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
