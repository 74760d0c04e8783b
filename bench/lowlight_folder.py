"""
Write a folder of low-light versions of a folder of frames (the seeded, documented transform).

Each frame ``k`` (name order) goes through :func:`vdna_pr_ros.evaluation.lowlight.low_light`
with seed ``k`` and is written as PNG under the same stem, so the night traverse can be
scored with any tool that reads image folders::

    python bench/lowlight_folder.py --src ../shared/data/gardens_point/day_left \
        --out runs/gp_day_left_lowlight
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import _common  # noqa: F401 (this checkout on sys.path)
import cv2
from tqdm import tqdm

from vdna_pr_ros.evaluation.lowlight import low_light  # noqa: E402
from vdna_pr_ros.io.images import read_image_file  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Transform every frame of ``--src`` into ``--out``."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--src', required=True)
    p.add_argument('--out', required=True)
    args = p.parse_args(argv)
    files = sorted(f for f in Path(args.src).iterdir()
                   if f.suffix.lower() in ('.jpg', '.jpeg', '.png'))
    if not files:
        p.error(f'--src {args.src!r} holds no .jpg/.png frames')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for k, f in enumerate(tqdm(files, desc='low light', unit='frame')):
        dark = low_light(read_image_file(f), k)
        cv2.imwrite(str(out / f'{f.stem}.png'), cv2.cvtColor(dark, cv2.COLOR_RGB2BGR))
    print(f'wrote {len(files)} frames to {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
