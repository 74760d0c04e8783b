"""
Where a verified pair's closure should land: the inlier profile's centre or its peak.

On the shared Corridor (``ref`` vs ``query``, development data), every query frame is verified
against the map frames up to ``--band`` places either side with the defaults' ORB features and
RANSAC. Each verified pair within ``--claims`` frames is then taken as a claim and localised
the way ``Verifier._localise`` does (its query frame against the map frames up to the radius
either side): to the inlier-weighted centre of those that verify (accepted windows) or to the
one with the most inliers (``verify.localise_unaccepted`` 'peak'). A claim is right within
``--tolerance`` frames (``ground_truth.csv``'s rule). Printed per rule and radius: the right
claims that stay right, the off claims moved into the tolerance, and the share of right claims
below which the peak joins fewer wrong frames than the centre::

    python bench/study_localise.py --out bench/results/study_localise.md
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import _common  # this checkout on sys.path; publish
import numpy as np
from tqdm import tqdm

from vdna_pr_ros.config import VerifyConfig  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402
from vdna_pr_ros.verification.features import FeatureExtractor  # noqa: E402
from vdna_pr_ros.verification.geometry import GeometryParams, verify_pair  # noqa: E402
from vdna_pr_ros.verification.verifier import localised_position  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / 'shared'


def inlier_band(ref: Path, query: Path, band: int) -> np.ndarray:
    """(Q, R) inliers of the verified pairs within ``band`` frames (0: rejected, -1: untried)."""
    cfg = VerifyConfig()
    extractor = FeatureExtractor.from_config(cfg)
    params = GeometryParams.from_config(cfg, extractor.norm)

    def described(folder: Path) -> list:
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in ('.jpg', '.png'))
        return [extractor.extract(read_image_file(p)) for p in files]
    q_feats, r_feats = described(query), described(ref)
    out = np.full((len(q_feats), len(r_feats)), -1, np.int64)
    for q in tqdm(range(len(q_feats)), desc='pairs', unit='query frame'):
        for m in range(max(0, q - band), min(len(r_feats), q + band + 1)):
            result = verify_pair(q_feats[q], r_feats[m], params)
            out[q, m] = result.inliers if result.verified else 0
    return out


def localise(inliers: np.ndarray, claim: int, radius: int, peak: bool) -> int:
    """Return the map frame a verified claim is localised to (``Verifier._localise``'s rule)."""
    found = [k for k in range(claim - radius, claim + radius + 1)
             if 0 <= k < len(inliers) and inliers[k] > 0]
    return found[localised_position([k - claim for k in found], inliers[found], peak)]


def tally(band: np.ndarray, claims: int, tol: int, radius: int, peak: bool) -> dict:
    """Right claims kept and off claims mended by one rule, per claimed offset too."""
    kept = right = mended = off = 0
    for q in range(band.shape[0]):
        for m in np.flatnonzero(band[q] > 0):
            if abs(m - q) > claims:
                continue
            landed = abs(localise(band[q], int(m), radius, peak) - q) <= tol
            if abs(m - q) <= tol:
                right, kept = right + 1, kept + landed
            else:
                off, mended = off + 1, mended + landed
    return {'kept': kept, 'right': right, 'mended': mended, 'off': off}


def break_even(centre: dict, peak: dict) -> float:
    """Share of right claims below which the peak leaves fewer wrong joins than the centre."""
    lose_c, lose_p = 1 - centre['kept'] / centre['right'], 1 - peak['kept'] / peak['right']
    miss_c, miss_p = 1 - centre['mended'] / centre['off'], 1 - peak['mended'] / peak['off']
    gain, cost = miss_c - miss_p, lose_p - lose_c
    return gain / (gain + cost) if gain + cost > 0 else float('nan')


def main(argv: list[str] | None = None) -> int:
    """Verify the band of pairs, tally both rules per radius, print (and write) the table."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--ref', default=str(SHARED / 'data/corridor/ref'))
    p.add_argument('--query', default=str(SHARED / 'data/corridor/query'))
    p.add_argument('--band', type=int, default=6, help='map frames tried either side')
    p.add_argument('--claims', type=int, default=3, help='claims up to this many frames off')
    p.add_argument('--tolerance', type=int, default=2)
    p.add_argument('--out', help='Markdown file to write')
    args = p.parse_args(argv)
    band = inlier_band(Path(args.ref), Path(args.query), args.band + 2)
    rows, found = [], {}
    for radius in (1, 2):
        for name, peak in (('centre', False), ('peak', True)):
            t = found[name, radius] = tally(band, args.claims, args.tolerance, radius, peak)
            wrong = t['right'] - t['kept'] + t['off'] - t['mended']
            rows.append(f'| {name} | {radius} | {t["kept"]} of {t["right"]} | {t["mended"]} of '
                        f'{t["off"]} | {wrong} |')
    lines = [f'# Localising verified claims: {args.ref} vs {args.query}', '',
             f'Claims: every verified pair up to {args.claims} frames off; right within '
             f'+-{args.tolerance}.', '',
             '| rule | radius | right claims kept | off claims mended | wrong joins |',
             '|---|---:|---:|---:|---:|', *rows, '',
             *(f'- radius {r}: the peak joins fewer wrong frames than the centre while under '
               f'{100 * break_even(found["centre", r], found["peak", r]):.1f} % of the claims '
               'are right' for r in (1, 2)), '',
             f'Command: `python bench/study_localise.py {" ".join(argv or sys.argv[1:])}`']
    return _common.publish('\n'.join(lines), args.out)


if __name__ == '__main__':
    sys.exit(main())
