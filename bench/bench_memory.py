"""
Peak memory and time of the offline tools (issue: one streaming pipeline).

Runs each tool as its own process under ``/usr/bin/time -v`` (peak resident set size, wall
time) and writes a Markdown table:

1. ``vdna-pr-eval`` (vdna-quantile, shared MobileNetV2, L = 5) on the first ``--subset``
   frames of Nordland summer vs winter, with the checkout given by ``--before`` and with this
   one, side by side; the two rankings must be identical (indices equal, distances within
   float tolerance).
2. ``vdna-pr-eval`` on the full shared Nordland summer vs winter (2,384 + 2,384 frames).
3. ``vdna-pr-map`` on generated bags of ``--map-lengths`` frames (Nordland summer frames
   cycled, 0.1 s apart, ``sensor_msgs/Image`` rgb8) with the same backbone and one
   calibration file (made on 300 summer frames), so each run is one pass over its bag.

Default batch size (8) everywhere, as the README's commands run.

Usage (from the repository root, venv active):
    python bench/bench_memory.py --before /tmp/before --subset 300 --map-lengths 1000 3000
        --full --out bench/results/memory.md
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile

from _common import MOBILENET as MODEL, REPO as ROOT, SHARED, write_result
import numpy as np

NORDLAND = SHARED / 'data' / 'nordland_64x32'


def timed(cmd: list[str], cwd: Path) -> dict:
    """Run ``cmd`` under /usr/bin/time -v; return peak RSS (MB), wall seconds, load."""
    load = os.getloadavg()[0]
    proc = subprocess.run(['/usr/bin/time', '-v', *cmd], cwd=cwd, capture_output=True,
                          text=True)
    if proc.returncode:
        sys.exit(f'{" ".join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}')
    rss = int(re.search(r'Maximum resident set size \(kbytes\): (\d+)', proc.stderr).group(1))
    wall = re.search(r'Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)',
                     proc.stderr).group(1)
    seconds = sum(float(part) * 60 ** i for i, part in enumerate(reversed(wall.split(':'))))
    return {'rss_mb': rss / 1024, 'wall_s': seconds, 'load': load,
            'load_after': os.getloadavg()[0], 'stdout': proc.stdout}


def subset(folder: Path, n: int, out: Path) -> Path:
    """Make a folder of symlinks to the first ``n`` images of ``folder``."""
    out.mkdir(parents=True, exist_ok=True)
    for name in sorted(p.name for p in folder.iterdir())[:n]:
        (out / name).symlink_to(folder / name)
    return out


def eval_cmd(map_dir: Path, query_dir: Path, json_path: Path) -> list[str]:
    """Return the measured vdna-pr-eval call."""
    return [sys.executable, '-m', 'vdna_pr_ros.cli.eval', '--map-source', str(map_dir),
            '--query-source', str(query_dir), '--backbone', f'onnx:{MODEL}',
            '--method', 'vdna-quantile', '--seq-len', '5', '--tolerance-frames', '1',
            '--json', str(json_path)]


def write_bag(path: Path, n: int) -> None:
    """Write n Nordland summer frames, cycled, as a ROS 2 bag of raw rgb8 images."""
    import cv2
    from vdna_pr_ros.io.bag_writer import write_image_bag
    files = sorted((NORDLAND / 'summer').iterdir())
    images = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    frames = ((1_600_000_000 * 10**9 + i * 10**8, images[i % len(images)]) for i in range(n))
    write_image_bag(path, frames)


def recall(doc: dict) -> str:
    """R@1 / R@5 in % of queries with a positive."""
    rec = doc['recall']['with_positive']
    return f'{100 * rec["1"]:.1f} / {100 * rec["5"]:.1f}'


def same_ranking(a: dict, b: dict) -> str:
    """Whether two results rank identically (indices equal, distances within 1e-5)."""
    ia, ib = (np.asarray(d['per_query']['top_k_indices']) for d in (a, b))
    da, db = (np.asarray(d['per_query']['top_k_distances'], float) for d in (a, b))
    if ia.shape != ib.shape:
        return 'no (shapes differ)'
    if not np.array_equal(ia, ib):
        return f'no ({int((ia != ib).any(axis=1).sum())} queries differ)'
    return f'yes (max |d| diff {np.abs(da - db).max():.1e})'


def row(what: str, code: str, frames: str, r: dict, extra: str = '') -> str:
    """One Markdown table row."""
    return (f'| {what} | {code} | {frames} | {r["rss_mb"]:.0f} | {r["wall_s"]:.0f} | '
            f'{r["load"]:.1f} / {r["load_after"]:.1f} | {extra} |')


def main() -> int:
    """Run the requested measurements; print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    p.add_argument('--before', help='checkout of the code before the change (side by side)')
    p.add_argument('--subset', type=int, default=300, help='frames per season, side by side')
    p.add_argument('--full', action='store_true', help='also the full 2,384 + 2,384 frames')
    p.add_argument('--map-lengths', type=int, nargs='*', default=[],
                   help='frames of the generated bags for vdna-pr-map')
    p.add_argument('--out', help='Markdown file to write')
    args = p.parse_args()
    rows = ['| run | code | frames | peak RSS MB | wall s | load avg (start / end) | notes |',
            '|---|---|---|---:|---:|---|---|']
    with tempfile.TemporaryDirectory(prefix='bench-memory-') as tmp:
        tmp = Path(tmp)
        if args.subset:
            seasons = [subset(NORDLAND / s, args.subset, tmp / 'sub' / s)
                       for s in ('summer', 'winter')]
            docs = {}
            for code, cwd in (('before', args.before), ('after', ROOT)):
                if cwd is None:
                    continue
                out = tmp / f'{code}.json'
                r = timed(eval_cmd(*seasons, out), Path(cwd))
                docs[code] = json.loads(out.read_text())
                note = f'R@1 / R@5 {recall(docs[code])}'
                if code == 'after' and 'before' in docs:
                    note += f'; same ranking as before: {same_ranking(docs["before"], docs[code])}'
                rows.append(row('vdna-pr-eval quantile, Nordland subset', code,
                                f'{args.subset} + {args.subset}', r, note))
                print(rows[-1], flush=True)
        calib = tmp / 'calib.pt'
        if args.map_lengths:
            # one calibration for every bag, so that each map run is one pass over its frames
            subprocess.run([sys.executable, '-m', 'vdna_pr_ros.cli.calibrate', '--backbone',
                            f'onnx:{MODEL}', '--images-source',
                            str(subset(NORDLAND / 'summer', 300, tmp / 'calib')),
                            '--out', str(calib)], cwd=ROOT, check=True, capture_output=True)
        for n in args.map_lengths:
            bag = tmp / f'bag{n}'
            write_bag(bag, n)
            r = timed([sys.executable, '-m', 'vdna_pr_ros.cli.map', '--map-source', str(bag),
                       '--backbone', f'onnx:{MODEL}', '--method', 'vdna-quantile',
                       '--calibration', str(calib), '--out', str(tmp / f'map{n}.pt')], ROOT)
            rows.append(row('vdna-pr-map quantile, generated bag', 'after', str(n), r,
                            r['stdout'].splitlines()[0][:60]))
            print(rows[-1], flush=True)
        if args.full:
            out = tmp / 'full.json'
            r = timed(eval_cmd(NORDLAND / 'summer', NORDLAND / 'winter', out), ROOT)
            rows.append(row('vdna-pr-eval quantile, full Nordland', 'after', '2384 + 2384', r,
                            f'R@1 / R@5 {recall(json.loads(out.read_text()))}'))
            print(rows[-1], flush=True)
    text = '\n'.join(rows) + '\n'
    print(text)
    if args.out:
        write_result(args.out, text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
