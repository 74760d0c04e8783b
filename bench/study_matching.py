"""
Matching study: normalisation x sequence length D x speed range, on cached window descriptors.

Reads the descriptors written by ``bench/study_features.py`` and runs the very objects the
node and ``vdna-pr-eval`` use (:class:`vdna_pr_ros.matching.stream.MatchingStream`): the causal
normaliser and the search once per normalisation, then the sequence matcher and the
acceptance for every D and speed range. Ground truth: window ``i`` of both traverses shows the
same place (``|i - j| <= tolerance``), i.e. the newest frames of the windows are compared
(``window_rule`` ``last`` of ``vdna-pr-bench``). Writes a Markdown table and a JSON file; the
table's first line names the pair, its part of the data and the rule.

Which part does what: defaults are chosen on the Nordland training part (``--pair
nordland_cal``, frames images-14250..19040, before the suggested split at images-19040) with
``--select``, which appends the best setting by R@1 and by recall at 99 % precision per speed
range; the validation part
(``nordland_val``) is then scored once with the chosen setting; Gardens Point (``gp``) is
evaluation only::

    python bench/study_matching.py --pair nordland_cal --select \
        --out bench/results/matching_nordland_train.md
    python bench/study_matching.py --pair nordland_val --normalisations standardise \
        --lengths 25 --speeds 0.8-1.25 --out bench/results/matching_nordland_val.md
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path
import sys
import time

import _common  # noqa: F401 (this checkout on sys.path)
import numpy as np


from vdna_pr_ros.config import MatchingConfig  # noqa: E402
from vdna_pr_ros.evaluation.operating import closure_calibration  # noqa: E402
from vdna_pr_ros.evaluation.precision import precision_summary  # noqa: E402
from vdna_pr_ros.maps.domain_stats import DomainStats  # noqa: E402
from vdna_pr_ros.maps.search import SearchIndex  # noqa: E402
from vdna_pr_ros.matching.acceptance import Acceptor  # noqa: E402
from vdna_pr_ros.matching.sequence import SequenceMatcher, speed_ratios  # noqa: E402
from vdna_pr_ros.matching.stream import map_statistics, MatchingStream  # noqa: E402

TOLERANCE = {'gp': 2, 'nordland_val': 1, 'nordland_cal': 1}
SPEEDS = {'1': (1.0, 1.0, 1), '0.8-1.25': (0.8, 1.25, 5), '0.5-2': (0.5, 2.0, 9)}
#: What each pair is for (printed on every table).
PART = {'gp': 'Gardens Point: evaluation only, never for choosing',
        'nordland_val': 'Nordland validation part (images-19050..23840): scored once with the '
                        'chosen setting, never for choosing',
        'nordland_cal': 'Nordland training part (images-14250..19040): for choosing defaults '
                        'and thresholds'}
RULE = 'ground truth: newest frames of the windows within the tolerance (window_rule last)'


def select(rows: list[dict]) -> list[str]:
    """Best setting per query statistics and speeds: by R@1, and by R@99%P (ratio)."""
    lines = []
    groups = sorted({(r['query_stats'], r['speeds']) for r in rows})
    for qs, speeds in groups:
        pool = [r for r in rows if (r['query_stats'], r['speeds']) == (qs, speeds)]
        for what, key in (('R@1', 'r1'), ('R@99%P (ratio)', 'ratio_r99')):
            # ties: R@1, R@5, then the shorter D
            best = max(pool, key=lambda r: (round(r[key], 6), round(r['r1'], 6),
                                            round(r['r5'], 6), -r['D'], -r['min_depth']))
            thr = best['ratio_t99']
            conf = best['confidence']
            lines.append(f'- {qs} query stats, speeds {speeds}, by {what}: '
                         f'**{best["normalisation"]}, D = {best["D"]}, min depth '
                         f'{best["min_depth"]}** (R@1 '
                         f'{100 * best["r1"]:.1f}, R@5 {100 * best["r5"]:.1f}, R@99%P (ratio) '
                         f'{100 * best["ratio_r99"]:.1f} at threshold '
                         f'{"-" if thr is None else f"{thr:.3f}"}; at 100 % precision '
                         f'{best["ratio_t100"]:.3f}; confidence logistic '
                         f'{conf["intercept"]:.3f} + {conf["slope"]:.3f} log ratio)')
    return lines


def shortlists(map_desc, query_desc, cfg: MatchingConfig):
    """Causally normalised queries searched against the normalised map: (dist, idx)."""
    stats = map_statistics(cfg, map_desc)
    batch = None
    if cfg.query_stats == 'batch':
        y = stats.project(query_desc)
        batch = DomainStats(stats.name, y.mean(0), (y * y).mean(0), len(y), stats.projection)
    stream = MatchingStream(cfg, stats, None, batch)
    nmap = stream.normalise_map(map_desc)
    index = SearchIndex(nmap.shape[1], kind='flat')
    index.add(nmap)
    queries = np.concatenate([stream.normalise(q) for q in query_desc])
    return index.search(queries, min(cfg.shortlist, len(nmap)))


def score(dist, idx, length, speeds, tol, cfg: MatchingConfig, n_map: int) -> dict:
    """Sequence-score and accept every query in order; recall and precision figures."""
    matcher = SequenceMatcher(length, speed_ratios(*speeds), min_steps=cfg.min_steps,
                              min_depth=cfg.min_depth)
    sp = speed_ratios(*speeds)
    acceptor = Acceptor(1.0, 1.0, cfg.neighbourhood, cfg.agree_k, cfg.agree_m, sp.min(),
                        sp.max())
    n = len(idx)
    top = np.full((n, 5), -1)
    best, ratio, agree = np.ones(n), np.ones(n), np.zeros(n, int)
    for i in range(n):
        res = matcher.step(idx[i], dist[i], n_map)
        m = min(5, res.entries.size)
        top[i, :m] = res.entries[:m]
        dec = acceptor.step(res, n_map)
        best[i], ratio[i], agree[i] = dec.score, dec.ratio, dec.consistency
    ok = np.abs(top - np.arange(n)[:, None]) <= tol
    ok &= top >= 0
    correct = ok[:, 0]
    pos = np.ones(n, bool)
    out = {'r1': float(correct.mean()), 'r5': float(ok.any(1).mean())}
    never = agree < cfg.agree_k  # k-of-m agreement fails: never accepted (score 2)
    for name, s in (('ratio', np.where(never, 2.0, ratio)),
                    ('score', np.where(never, 2.0, best))):
        summ = precision_summary(s, np.ones(n, bool), correct, pos, name)
        out[f'{name}_r100'] = summ['recall_at_100_precision']
        out[f'{name}_r99'] = summ['recall_at_99_precision']
        out[f'{name}_t99'] = summ['threshold_at_99_precision']
    # the loop-closure decision's fallback threshold and confidence (maps without their own)
    fallback, confidence = closure_calibration(np.where(never, 2.0, ratio), correct, pos)
    out['ratio_t100'], out['confidence'] = fallback, confidence.to_dict()
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the grid and write the table."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument('--pair', default='nordland_val', choices=list(TOLERANCE))
    p.add_argument('--descriptors', default='runs/study/{pair}-vdna-quantile-all-L5')
    p.add_argument('--normalisations', nargs='+',
                   default=['none', 'center', 'standardise', 'whiten:128'])
    p.add_argument('--query-stats', nargs='+', default=['causal'])
    p.add_argument('--lengths', nargs='+', type=int, default=[1, 5, 10, 15, 20, 25])
    p.add_argument('--speeds', nargs='+', default=list(SPEEDS), choices=list(SPEEDS))
    p.add_argument('--min-depths', nargs='+', type=int, default=[MatchingConfig().min_depth],
                   help='adaptive depth: shortest sub-sequence scored (>= D: off)')
    p.add_argument('--min-steps', nargs='+', type=int, default=[MatchingConfig().min_steps],
                   help='fewest path steps inside the map for a path to score')
    p.add_argument('--select', action='store_true',
                   help='append the best setting by R@1 and by R@99%%P per speed range '
                        '(refused on gp and nordland_val: choose on the training part)')
    p.add_argument('--out', required=True)
    args = p.parse_args(argv)
    if args.select and args.pair != 'nordland_cal':
        p.error(f'--select chooses defaults: use --pair nordland_cal (the Nordland training '
                f'part), not {args.pair} ({PART[args.pair]})')
    folder = Path(args.descriptors.format(pair=args.pair))
    map_desc, query_desc = np.load(folder / 'map.npy'), np.load(folder / 'query.npy')
    tol = TOLERANCE[args.pair]
    rows = []
    for norm in args.normalisations:
        for qs in args.query_stats:
            cfg = dataclasses.replace(MatchingConfig(), normalisation=norm, query_stats=qs)
            t0 = time.perf_counter()
            dist, idx = shortlists(map_desc, query_desc, cfg)
            took = time.perf_counter() - t0
            for speeds in args.speeds:
                for length in args.lengths:
                    for low, steps in itertools.product(args.min_depths, args.min_steps):
                        res = score(dist, idx, length, SPEEDS[speeds], tol, dataclasses.replace(
                            cfg, min_depth=low, min_steps=steps), len(map_desc))
                        rows.append({'normalisation': norm, 'query_stats': qs, 'D': length,
                                     'min_depth': min(low, length), 'min_steps': steps,
                                     'speeds': speeds, **res})
                    print(json.dumps(rows[-1]), flush=True)
            print(f'# {norm}/{qs}: normalise + search {took:.1f} s', flush=True)
    head = ('| normalisation | query stats | speeds | D | min depth | min steps | R@1 | R@5 | '
            'R@100%P (ratio) | '
            'R@99%P (ratio) | ratio thr @99%P | R@100%P (score) | R@99%P (score) |')
    agree = MatchingConfig()
    lines = [f'Pair {args.pair}: {len(map_desc)} map / {len(query_desc)} query windows, '
             f'+-{tol}; precision columns with {agree.agree_k}-of-{agree.agree_m} agreement',
             '', f'{PART[args.pair]}; {RULE}.', '', head, '|' + '---|' * 13]
    fmt = lambda v: '-' if v is None else f'{v:.3f}'  # noqa: E731
    for r in rows:
        lines.append(f'| {r["normalisation"]} | {r["query_stats"]} | {r["speeds"]} | {r["D"]} '
                     f'| {r["min_depth"]} | {r["min_steps"]} | {100 * r["r1"]:.1f} | '
                     f'{100 * r["r5"]:.1f} | '
                     f'{100 * r["ratio_r100"]:.1f} | {100 * r["ratio_r99"]:.1f} | '
                     f'{fmt(r["ratio_t99"])} | {100 * r["score_r100"]:.1f} | '
                     f'{100 * r["score_r99"]:.1f} |')
    if args.select:
        lines += ['', 'Selected on this part (by R@1 or by R@99%P; ties: R@1, R@5, then the '
                  'shorter D):', '']
        lines += select(rows)
    lines += ['', f'Command: `python bench/study_matching.py {" ".join(argv or sys.argv[1:])}`']
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text('\n'.join(lines) + '\n')
    Path(args.out).with_suffix('.json').write_text(json.dumps(rows, indent=1))
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
