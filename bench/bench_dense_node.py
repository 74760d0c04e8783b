"""
The node's decision and verification cost on 64x32 frames: the cascade's dense stage, in order.

The Nordland validation part as a robot would meet it: ``vdna-pr-map`` of the summer frames
(the map stores each entry's dense grid: its frames are too small for ORB), then the winter
frames through the node's own code path (``run_in_order``: the live runner without threads or
a time budget, so that every window is verified), once with ``verify.dense`` on (the default)
and once off (the ratio fallback alone). Per variant: loop closures, right and wrong (the
winter frame within +-1 of the summer frame it is matched to, the results table's
tolerance), what decided them, the verification time per window (p50 / p95) and the map
file's size per entry.

Usage: python bench/bench_dense_node.py [--shared ../shared] [--workdir runs/dense_node]
       [--out bench/results/dense_node.md]
"""

from __future__ import annotations

import argparse
from collections import Counter
import logging
from pathlib import Path
import sys

from _common import load_average, passive_openmp, publish, SHARED

passive_openmp()

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from vdna_pr_ros.cli import map as map_cli  # noqa: E402
from vdna_pr_ros.config import config_from_dict  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.pipeline.live import LivePipeline  # noqa: E402
from vdna_pr_ros.pipeline.run_records import Frame  # noqa: E402
from vdna_pr_ros.pipeline.runner import run_in_order  # noqa: E402

START, FRAMES = 1904, 480  # the validation part (the results table's --query-start 1904)
PERIOD_NS = 1_000_000_000


def build_map(shared: Path, work: Path) -> Path:
    """``vdna-pr-map`` of the summer frames of the part (stamp = index seconds)."""
    out = work / 'nordland_val_summer.pt'
    if not out.exists():
        map_cli.main(['--backbone', f'onnx:{shared / "models" / "mobilenet_v2_1.0_224.onnx"}',
                      '--map-source', str(shared / 'data' / 'nordland_64x32' / 'summer'),
                      '--map-period', '1', '--map-start', str(START),
                      '--map-stop', str(START + FRAMES - 1), '--out', str(out)])
    return out


def run(map_path: Path, frames: list[Path], dense: str) -> list:
    """Run the winter frames through the node's code path; return every window's output."""
    cfg = config_from_dict({'node': {'map_path': str(map_path)},
                            'verify': {'dense': dense, 'budget_ms': 0.0}})
    outputs: list = []
    stream = (Frame(read_image_file(p), (START + i) * PERIOD_NS, 'camera')
              for i, p in enumerate(tqdm(frames, desc=f'dense {dense}', leave=False)))
    run_in_order(LivePipeline(cfg), stream, outputs.append, logging.getLogger('bench'))
    return outputs


def summarise(outputs: list) -> dict:
    """Closures, right, wrong, decided by, verification time per window."""
    closed, right, how = 0, 0, Counter()
    for out in outputs:
        closure = out.result.closure
        if closure is None or not closure.loop_closure:
            continue
        best = out.result.candidates[0]
        closed += 1
        right += abs(out.result.stamp_ns - best['stamp_ns']) <= PERIOD_NS
        how[f'{closure.decided_by} ({closure.verifier or "-"})'] += 1
    verify_ms = np.array([1e3 * out.latency_s.get('verify', 0.0) for out in outputs])
    return {'windows': len(outputs), 'closed': closed, 'right': right, 'how': dict(how),
            'p50': float(np.median(verify_ms)), 'p95': float(np.percentile(verify_ms, 95))}


def main() -> int:
    """Build the map, run both variants, print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--shared', default=str(SHARED))
    p.add_argument('--workdir', default='runs/dense_node')
    p.add_argument('--out', default='')
    args = p.parse_args()
    shared, work = Path(args.shared), Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    map_path = build_map(shared, work)
    winter = sorted((shared / 'data' / 'nordland_64x32' / 'winter').iterdir())
    frames = winter[START:START + FRAMES]
    rows = ['| verify.dense | windows | loop closures | right | wrong | recall | decided by | '
            'verify p50 / p95 per window |', '|---|---:|---:|---:|---:|---:|---|---:|']
    for dense in ('not_verifiable', 'off'):
        s = summarise(run(map_path, frames, dense))
        how = ', '.join(f'{k}: {v}' for k, v in sorted(s['how'].items()))
        rows.append(f'| {dense} | {s["windows"]} | {s["closed"]} | {s["right"]} | '
                    f'{s["closed"] - s["right"]} | {100 * s["right"] / s["windows"]:.1f} % | '
                    f'{how} | {s["p50"]:.1f} / {s["p95"]:.1f} ms |')
    size = map_path.stat().st_size / FRAMES / 1e3
    text = (f'# The node on 64x32 frames: the dense stage in the decision (Nordland '
            f'validation part)\n\nMap: `vdna-pr-map` of summer frames {START}..'
            f'{START + FRAMES - 1} ({size:.0f} kB per entry with the dense grids); queries: '
            f"the winter frames, in order through the node's code path (`run_in_order`, no "
            f'time budget); right: within +-1 frame. Load average {load_average()}.\n\n'
            + '\n'.join(rows) + '\n\nCommand: `python bench/bench_dense_node.py`\n')
    return publish(text, args.out)


if __name__ == '__main__':
    sys.exit(main())
