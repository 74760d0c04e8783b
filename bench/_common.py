"""
What the scripts in ``bench/`` share: the checkout, the paths, the environment, result files.

Every script starts with ``import _common`` (``bench/`` is ``sys.path[0]`` when a script runs
as ``python bench/<script>.py``), before numpy, faiss or torch are imported, so that:

- this checkout's ``vdna_pr_ros`` is importable, with or without ``scripts/env.sh``;
- :func:`passive_openmp` can size thread pools before the libraries that read them load.

Paths: :data:`REPO` (the checkout), :data:`RESULTS` (``bench/results``), :data:`SHARED` (the
project's shared data: ``$VDNA_PR_SHARED``, else ``../shared`` beside the checkout, as the tests
and ``vdna-pr-bench`` find it) and :data:`MOBILENET` (the shared MobileNetV2 ONNX file).
"""

from __future__ import annotations

import os
from pathlib import Path
import sys
from typing import Sequence

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / 'bench'
RESULTS = BENCH / 'results'
SHARED = Path(os.environ.get('VDNA_PR_SHARED', REPO.parent / 'shared'))
MOBILENET = SHARED / 'models' / 'mobilenet_v2_1.0_224.onnx'

if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # this checkout's package, with or without env.sh


def passive_openmp(blas_threads: str | None = None) -> None:
    """
    Let idle OpenMP threads sleep (and size OpenBLAS) unless the caller's shell set them.

    Call before numpy / faiss load: on a shared CPU, spinning OpenMP workers turn a 0.5 ms
    search into 5-10 ms.
    """
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    if blas_threads is not None:
        os.environ.setdefault('OPENBLAS_NUM_THREADS', blas_threads)


def option_value(argv: Sequence[str], flag: str, default: str) -> str:
    """Return ``flag``'s value in ``argv`` (``--flag v`` or ``--flag=v``) before argparse runs."""
    for i, arg in enumerate(argv):
        if arg.startswith(flag + '='):
            return arg.split('=', 1)[1]
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
    return default


def load_average(sep: str = ' / ') -> str:
    """Return the 1 / 5 / 15-minute load averages, two decimals each."""
    return sep.join(f'{v:.2f}' for v in os.getloadavg())


def mobilenet(shared: str | Path, layers: Sequence[str] | None = None):
    """Return the shared MobileNetV2 ONNX backbone (default layers, or ``layers``), 1 thread."""
    from vdna_pr_ros.backbones import build_backbone  # after passive_openmp (numpy, torch)
    from vdna_pr_ros.config import BackboneConfig
    weights = Path(shared) / 'models' / 'mobilenet_v2_1.0_224.onnx'
    return build_backbone(BackboneConfig(kind='onnx', weights=str(weights),
                                         layers=list(layers or []), threads=1))


def publish(text: str, out: str | Path | None) -> int:
    """Print ``text`` and write it to ``out`` when given; return 0, the script's exit code."""
    print(text)
    if out:
        write_result(out, text)
    return 0


def write_result(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` (folders created, one trailing newline); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text if text.endswith('\n') else text + '\n')
    return path
