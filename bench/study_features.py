"""
Window descriptors of the study pairs, cached once (one backbone pass per traverse).

Uses the benchmark's cached per-frame features (``vdna_pr_ros.benchmark.data``, the same cache
folders ``vdna-pr-bench config/bench_shared.yaml`` uses) and writes, per pair, the map and query
window descriptors of one method and L as ``.npy`` files: the matching study
(``bench/study_matching.py``) then never touches the backbone.

    python bench/study_features.py --pairs gp nordland_val nordland_cal --out runs/study
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path
import sys
import time

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np


from vdna_pr_ros.backbones import build_backbone  # noqa: E402
from vdna_pr_ros.benchmark.data import method_config, prepare_dataset  # noqa: E402
from vdna_pr_ros.benchmark.spec import DatasetSpec, load_bench, MethodSpec  # noqa: E402
from vdna_pr_ros.methods import build_method  # noqa: E402

#: The study pairs: Gardens Point (evaluation only), the Nordland validation part (choosing
#: defaults) and a calibration pair from the Nordland training part (choosing thresholds).
PAIRS = {
    'gp': {'name': 'Gardens Point', 'map': '{s}/data/gardens_point/day_right',
           'query': '{s}/data/gardens_point/day_left', 'tolerance': 2},
    'nordland_val': {'name': 'Nordland', 'map': '{s}/data/nordland_64x32/summer',
                     'query': '{s}/data/nordland_64x32/winter', 'tolerance': 1, 'start': 1904},
    'nordland_cal': {'name': 'Nordland calibration', 'map': '{s}/data/nordland_64x32/summer',
                     'query': '{s}/data/nordland_64x32/winter', 'tolerance': 1,
                     'start': 1424, 'stop': 1904},
}


def main(argv: list[str] | None = None) -> int:
    """Extract (or reuse) features and write window descriptors per pair."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument('--pairs', nargs='+', default=list(PAIRS), choices=list(PAIRS))
    p.add_argument('--config', default='config/bench_shared.yaml')
    p.add_argument('--shared', default='../shared')
    p.add_argument('--method', default='vdna-quantile')
    p.add_argument('--selection', default='all')
    p.add_argument('--seq-len', type=int, default=5)
    p.add_argument('--bins', type=int, default=None,
                   help="histogram bins (default: the config's vdna.bins); the output folder "
                        'then ends in -b<bins>')
    p.add_argument('--out', default='runs/study')
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    spec = load_bench(args.config, shared=args.shared)
    suffix = ''
    if args.bins is not None:
        spec.config = dataclasses.replace(
            spec.config, vdna=dataclasses.replace(spec.config.vdna, bins=args.bins))
        suffix = f'-b{args.bins}'
    spec.methods = [MethodSpec(label=args.method, method=args.method,
                               selection=args.selection)]
    backbone = build_backbone(spec.config.backbone)
    for key in args.pairs:
        ds = DatasetSpec(**{k: (v.format(s=args.shared) if isinstance(v, str) else v)
                            for k, v in PAIRS[key].items()})
        t0 = time.perf_counter()
        run = prepare_dataset(spec, ds, backbone)
        method = build_method(method_config(spec.methods[0]), run.calibration.meta())
        method.fit(run.map_feats)
        out = Path(args.out) / f'{key}-{args.method}-{args.selection}-L{args.seq_len}{suffix}'
        out.mkdir(parents=True, exist_ok=True)
        for which, feats in (('map', run.map_feats), ('query', run.query_feats)):
            desc = method.window_descriptors(feats, args.seq_len)
            np.save(out / f'{which}.npy', desc)
        print(f'{key}: {len(run.map_feats)} frames, descriptors in {out} '
              f'({time.perf_counter() - t0:.0f} s)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
