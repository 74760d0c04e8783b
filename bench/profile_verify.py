#!/usr/bin/env python3
"""
Where the node's verification time goes, per window: extraction, matching, RANSAC, pairs.

The node's own code path in order (``run_in_order``: the live runner without threads or a
time budget) on the map ``bench/bench_node.py`` benchmarks (``vdna-pr-map`` of the Gardens
Point day_right bag grown to ``--entries`` entries) and the day_left frames, with the
verifier's pieces timed: query-frame ORB extraction, descriptor matching, RANSAC, and the
claimed pairs computed or found in the verifier's memo. Speed only: nothing is tuned here.
``--set key=value`` overrides config fields (``verify.upsample_to=0``), the map rebuilt under
``--workdir`` when an extractor setting changes (``--bins`` sets its histogram bins).

Usage: python bench/profile_verify.py [--shared ../shared] [--entries 10000] [--frames 200]
       [--workdir runs/profile_verify] [--set verify.max_features=1000 ...] [--out FILE]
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
import cv2  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from vdna_pr_ros.config import Config  # noqa: E402
from vdna_pr_ros.pipeline.live import LivePipeline  # noqa: E402
from vdna_pr_ros.pipeline.run_records import Frame  # noqa: E402
from vdna_pr_ros.pipeline.runner import run_in_order  # noqa: E402
from vdna_pr_ros.ros import messages, replay  # noqa: E402
from vdna_pr_ros.verification import EXTRACTOR_KEYS, features, geometry, verifier  # noqa: E402

#: Timed pieces of one window's verification.
PARTS = ('extract', 'match', 'ransac')
COUNTS = ('extract_n', 'pairs', 'memo_hits', 'candidates_tried')


class Probe:
    """Counters and clocks around the verifier's pieces (monkeypatched for this script)."""

    def __init__(self) -> None:
        """Patch the extractor, the matcher, RANSAC and the pair memo."""
        self.now: dict[str, float] = {}
        self.windows: list[dict] = []
        self._timed(features.FeatureExtractor, 'extract', 'extract')
        self._timed(geometry, 'match', 'match')
        self._timed(cv2, 'findFundamentalMat', 'ransac')
        self._timed(cv2, 'findEssentialMat', 'ransac')
        get = verifier.PairMemo.get

        def counted_get(memo, key):
            found = get(memo, key)
            self.now['memo_hits' if found is not None else 'pairs'] = \
                self.now.get('memo_hits' if found is not None else 'pairs', 0) + 1
            return found
        verifier.PairMemo.get = counted_get
        verify = verifier.Verifier.verify

        def window(ver, query, entries, *args, **kwargs):
            self.now = {}
            start = time.perf_counter()
            out = verify(ver, query, entries, *args, **kwargs)
            self.now['verify'] = time.perf_counter() - start
            self.now['candidates_tried'] = sum(r.status not in ('off', 'skipped') for r in out)
            self.now['verified'] = int(bool(out) and out[0].verified)
            self.windows.append(self.now)
            return out
        verifier.Verifier.verify = window

    def _timed(self, owner, name: str, part: str) -> None:
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.now[part] = self.now.get(part, 0.0) + time.perf_counter() - start
                if part == 'extract':
                    self.now['extract_n'] = self.now.get('extract_n', 0) + 1
        setattr(owner, name, timed)


def apply_overrides(cfg: Config, pairs: list[str]) -> Config:
    """Apply ``section.key=value`` overrides (values parsed as Python literals) to a copy."""
    import ast
    for pair in pairs:
        key, value = pair.split('=', 1)
        section, name = key.split('.')
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            pass
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(
            getattr(cfg, section), **{name: value})})
    return cfg


def extractor_yaml(cfg: Config, work: Path) -> tuple[str, Path] | None:
    """Return the map's config when ``cfg`` extracts other local features than the default."""
    wanted = {k: getattr(cfg.verify, k) for k in EXTRACTOR_KEYS}
    default = {k: getattr(Config().verify, k) for k in EXTRACTOR_KEYS}
    changed = {k: v for k, v in wanted.items() if v != default[k]}
    if not changed:
        return None
    tag = '_'.join(f'{k}{v}' for k, v in sorted(changed.items()))
    path = work / f'{tag}.yaml'
    work.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({'verify': changed}))
    return tag, path


def report(windows: list[dict], args, load: float) -> str:
    """Markdown: per-window medians / p95 of each piece and count."""
    rows = [w for w in windows if 'verify' in w]

    def stat(key: str, scale: float = 1.0) -> tuple[float, float]:
        values = np.array([w.get(key, 0.0) for w in rows]) * scale
        return float(np.median(values)), float(np.percentile(values, 95))
    lines = [f'`python bench/profile_verify.py --entries {args.entries} --frames {args.frames}'
             + ''.join(f' --set {s}' for s in args.set) + f'`: {len(rows)} verified windows, '
             f'in order (no threads, no budget), load average {load:.1f}.', '',
             '| per window | p50 | p95 | mean |', '|---|---:|---:|---:|']
    for key in ('verify',) + PARTS:
        p50, p95 = stat(key, 1e3)
        mean = 1e3 * float(np.mean([w.get(key, 0.0) for w in rows]))
        lines.append(f'| {key} ms | {p50:.2f} | {p95:.2f} | {mean:.2f} |')
    for key in COUNTS:
        p50, p95 = stat(key)
        mean = float(np.mean([w.get(key, 0) for w in rows]))
        lines.append(f'| {key} | {p50:.0f} | {p95:.0f} | {mean:.2f} |')
    verified = sum(w.get('verified', 0) for w in rows)
    lines += ['', f'Rank-1 candidate verified in {verified} of {len(rows)} windows.']
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the day_left frames through the node's runner in order and report."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--shared', default=str(_common.SHARED))
    p.add_argument('--entries', type=int, default=10_000)
    p.add_argument('--frames', type=int, default=200)
    p.add_argument('--workdir', default='runs/profile_verify')
    p.add_argument('--set', nargs='+', action='extend', default=[],
                   help='config overrides section.key=value')
    p.add_argument('--out', help='write the table here too')
    args = p.parse_args(argv)
    inputs = shared_inputs(Path(args.shared))
    if inputs is None:
        return 1
    model, right, left = inputs
    cfg = apply_overrides(Config(), args.set)
    big = benchmark_map(Path(args.workdir), model, right, args.entries,
                        config=extractor_yaml(cfg, Path(args.workdir)))
    cfg = dataclasses.replace(cfg, node=dataclasses.replace(cfg.node, map_path=str(big)))
    bag = replay.read_bag_images(left)
    rgbs = [messages.image_to_rgb(m, f'{left} #{i}', 10**8) for i, m in enumerate(bag.messages)]
    probe = Probe()
    live = LivePipeline(cfg)
    live.warm_up()
    frames = (Frame(rgbs[i % len(rgbs)], 1_600_000_000 * 10**9 + i * 250_000_000)
              for i in range(args.frames))
    run_in_order(live, frames, lambda out: None, _Quiet())
    text = report(probe.windows, args, os.getloadavg()[0])
    print(text)
    if args.out:
        Path(args.out).write_text('# Verification profile (bench/profile_verify.py)\n\n'
                                  + text + '\n')
    return 0


class _Quiet:
    """A logger that drops the runner's rate-limited warnings."""

    def warn(self, *args, **kwargs) -> None:
        """Drop a warning."""

    warning = info = error = debug = warn


if __name__ == '__main__':
    sys.exit(main())
