"""
Online loop closure on one stream: a traverse, then its revisit, through the node's runner.

The node's default pipeline in online mode (``node.online``, no prebuilt map) sees the
``--ref`` folder then the ``--query`` folder as one camera stream (stamps ``--period`` apart)
and builds its map as it goes; the revisit starts at the trajectory's first place, so the
first revisit windows can only close a loop against the first map entries (the trajectory's
boundary). The runner is the node's (:func:`~vdna_pr_ros.pipeline.runner.run_in_order`: the
node's numbers for a camera slow enough never to drop a frame). Ground truth: query frame
``i`` shows ref frames ``i - tol .. i + tol`` (the Corridor's ``ground_truth.csv`` rule), a
window is judged by its newest frame. Defaults: the shared Corridor, calibration from
Gardens Point ``day_right`` (domain ranges only, nothing is tuned on it)::

    python bench/bench_online_loop.py --out bench/results/online_loop.md
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
import subprocess
import sys

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np

from vdna_pr_ros.config import config_from_dict  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.pipeline.live import LivePipeline  # noqa: E402
from vdna_pr_ros.pipeline.run_records import Frame  # noqa: E402
from vdna_pr_ros.pipeline.runner import run_in_order  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / 'shared'
T0 = 1_600_000_000 * 10**9


def frames_of(folder: Path) -> list[np.ndarray]:
    """Every image of ``folder``, in name order."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in ('.jpg', '.png'))
    return [read_image_file(p) for p in files]


def calibration(path: Path, source: Path, backbone: str) -> Path:
    """Return ``path``, calibrating on ``source`` with vdna-pr-calibrate first if missing."""
    if not path.is_file():
        subprocess.run([str(REPO / 'bin' / 'vdna-pr-calibrate'), '--backbone', backbone,
                        '--images-source', str(source), '--out', str(path)], check=True)
    return path


def joined_pair(out, entry_stamp: dict[int, int]) -> tuple[int, int] | None:
    """Stamps of the frames a loop closure joins: its verifying pair (the LoopClosure's)."""
    check = out.result.candidates[0].get('verification') or {}
    if check.get('query_stamp_ns') is None or check.get('map_entry') not in entry_stamp:
        return None
    return int(check['query_stamp_ns']), entry_stamp[int(check['map_entry'])]


def score(outputs, n_ref: int, period: int, tol: int) -> dict:
    """
    Loop closures of the revisit windows: how many, how many right, the first one.

    Rank 1 is judged by the window's newest frame, a loop closure by the two frames it joins
    (what a back-end receives): both within ``tol`` frames of the ground truth.
    """
    entry_stamp = {out.result.added_entry: out.result.stamp_ns for out in outputs
                   if out.result.added_entry is not None}
    rows, wrong = [], []
    for out in outputs:
        k = (out.result.stamp_ns - T0) // period
        if k < n_ref + len(out.result.window_stamps) - 1:
            continue  # a window with ref frames: not a revisit window
        i = k - n_ref
        best = out.result.candidates[0] if out.result.candidates else None
        closure = out.result.closure
        right = best is not None and abs((best['stamp_ns'] - T0) // period - i) <= tol
        pair = joined_pair(out, entry_stamp) if closure.loop_closure else None
        if pair is not None:
            q, m = ((stamp - T0) // period for stamp in pair)
            joins = f'joins revisit frame {q - n_ref} to map frame {m}'
            closed_right = abs(q - n_ref - m) <= tol
        else:
            joins, closed_right = 'joins newest frames', right
        rows.append((i, closure.loop_closure, closure.accepted, right, closed_right,
                     str(closure.decided_by)))
        if (closure.accepted and not right) or (closure.loop_closure and not closed_right):
            wrong.append(f'  - revisit frame {i} -> map frame '
                         f'{(best["stamp_ns"] - T0) // period}: loop closure '
                         f'{closure.loop_closure} ({joins}), accepted {closure.accepted}, '
                         f'inliers {(best.get("verification") or {}).get("inliers")}, ratio '
                         f'{out.result.decision.ratio:.3f}, path speed {best["speed"]:.2f}')
    i, closed, accepted, right, closed_right, by = (np.array(c) for c in zip(*rows))
    first = int(i[closed].min()) if closed.any() else None
    return {'revisit_windows': len(rows), 'closures': int(closed.sum()),
            'correct_closures': int((closed & closed_right).sum()),
            'accepted': int(accepted.sum()), 'accepted_wrong': int((accepted & ~right).sum()),
            'first_closure_frame': first, 'rank1_right': int(right.sum()),
            'decided_by': {str(k): int(((by == k) & closed).sum()) for k in set(by[closed])},
            'wrong': wrong}


def main(argv: list[str] | None = None) -> int:
    """Run the stream and print (and optionally write) the loop-closure figures."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--ref', default=str(SHARED / 'data/corridor/ref'))
    p.add_argument('--query', default=str(SHARED / 'data/corridor/query'))
    p.add_argument('--calibrate-on', default=str(SHARED / 'data/gardens_point/day_right'))
    p.add_argument('--calibration', default='runs/online_loop/calibration.pt')
    p.add_argument('--backbone', default=f'onnx:{SHARED}/models/mobilenet_v2_1.0_224.onnx')
    p.add_argument('--period', type=float, default=0.5, help='seconds between frames')
    p.add_argument('--tolerance', type=int, default=2)
    p.add_argument('--set', nargs='*', default=[], metavar='SECTION.KEY=VALUE',
                   help='config overrides, e.g. matching.min_steps=10')
    p.add_argument('--out', help='Markdown file to write')
    args = p.parse_args(argv)
    Path(args.calibration).parent.mkdir(parents=True, exist_ok=True)
    calib = calibration(Path(args.calibration), Path(args.calibrate_on), args.backbone)
    kind, weights = args.backbone.split(':', 1)
    data = {'backbone': {'kind': kind, 'weights': weights},
            'vdna': {'calibration': str(calib)}, 'node': {'online': True}}
    for item in args.set:
        key, value = item.split('=', 1)
        section, name = key.split('.', 1)
        data.setdefault(section, {})[name] = type(getattr(
            getattr(config_from_dict(None), section), name))(
            value if value not in ('true', 'false') else value == 'true')
    cfg = config_from_dict(data)
    ref, query = frames_of(Path(args.ref)), frames_of(Path(args.query))
    period = int(args.period * 1e9)
    stream = [Frame(rgb, T0 + k * period, 'camera') for k, rgb in enumerate(ref + query)]
    outputs = []
    run_in_order(LivePipeline(cfg), stream, outputs.append, logging.getLogger('bench'))
    res = score(outputs, len(ref), period, args.tolerance)
    n = res['revisit_windows']
    lines = [f'Online loop closure, one stream: {args.ref} ({len(ref)} frames) then '
             f'{args.query} ({len(query)}), {args.period} s apart; overrides: '
             f'{" ".join(args.set) or "none (defaults)"}', '',
             f'- revisit windows: {n}; rank 1 right: {res["rank1_right"]}',
             f'- loop closures: {res["closures"]} ({100 * res["closures"] / n:.1f} % of the '
             f'revisit windows), {res["correct_closures"]} correct (the frames they join within '
             f'+-{args.tolerance}); first at revisit frame '
             f'{res["first_closure_frame"]}; decided by {res["decided_by"]}',
             f'- accepted: {res["accepted"]}, {res["accepted_wrong"]} of them wrong (beyond '
             f'+-{args.tolerance} frames of the newest); wrong closures or accepted wrong:',
             *res['wrong'], '',
             f'Command: `python bench/bench_online_loop.py {" ".join(argv or sys.argv[1:])}`']
    print('\n'.join(lines))
    if args.out:
        Path(args.out).write_text('\n'.join(lines) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
