"""
SeqSLAM (Milford and Wyeth 2012): sequence matching of tiny patch-normalised frames.

Each frame's RGB thumbnail becomes a 64 x 32 grey image normalised per 8 x 8 patch (zero mean,
unit standard deviation). The difference matrix holds the mean absolute difference between every
map and query frame; local contrast enhancement normalises each entry by the mean and standard
deviation of its neighbourhood of ``window`` map frames (for its query frame). A query window of
``ds`` frames ending at query frame j is scored against map frame i as the mean enhanced
difference along the straight line through (i, j) of slope v map frames per query frame, the
best (lowest) over a range of velocities v. Map frames before the start of the traverse are
clipped to the first one.

As a matcher it ranks map windows directly (:meth:`SeqSlam.rank`); the map entry of a window is
scored by the line ending at the window's last frame, ``ds`` is the query window length.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.features.windows import WindowBatch
from vdna_pr_ros.methods import Method

#: (width, height) of the downsampled grey frames (the openSeqSLAM default for Nordland).
IMAGE_SIZE = (64, 32)
PATCH = 8
#: Map frames of the local contrast-enhancement neighbourhood.
CONTRAST_WINDOW = 10
VELOCITIES = tuple(np.round(np.linspace(0.8, 1.25, 10), 3))
#: Query frames per chunk of the difference matrix.
DIFF_CHUNK = 256


def patch_normalise(thumbs: np.ndarray, size: tuple[int, int] = IMAGE_SIZE,
                    patch: int = PATCH) -> torch.Tensor:
    """(F, h, w, 3) uint8 RGB -> (F, height * width) float32 patch-normalised grey frames."""
    width, height = size
    if width % patch or height % patch:
        raise ConfigError(f'SeqSLAM image size {size} is not a multiple of the patch {patch}')
    frames = np.asarray(thumbs)
    grey = np.stack([cv2.resize(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY),
                                size, interpolation=cv2.INTER_AREA) for f in frames])
    x = torch.from_numpy(grey.astype(np.float32))
    n = x.shape[0]
    blocks = x.reshape(n, height // patch, patch, width // patch, patch)
    mean = blocks.mean(dim=(2, 4), keepdim=True)
    std = blocks.std(dim=(2, 4), keepdim=True, unbiased=False).clamp_min(1e-3)
    return ((blocks - mean) / std).reshape(n, -1)


def difference_matrix(map_frames: torch.Tensor, query_frames: torch.Tensor) -> torch.Tensor:
    """(M, Q) mean absolute difference between every map and query frame."""
    parts = [torch.cdist(map_frames, query_frames[i:i + DIFF_CHUNK], p=1)
             for i in range(0, query_frames.shape[0], DIFF_CHUNK)]
    return torch.cat(parts, dim=1) / map_frames.shape[1]


def enhance_contrast(diff: torch.Tensor, window: int = CONTRAST_WINDOW) -> torch.Tensor:
    """Normalise each entry by the mean/std of its ``window`` map-frame neighbourhood."""
    m = diff.shape[0]
    half = window // 2
    pad = torch.zeros((1, diff.shape[1]), dtype=torch.float64)
    csum = torch.cat([pad, torch.cumsum(diff.double(), dim=0)])
    csq = torch.cat([pad, torch.cumsum(diff.double() ** 2, dim=0)])
    lo = (torch.arange(m) - half).clamp(min=0)
    hi = (torch.arange(m) + half + 1).clamp(max=m)
    count = (hi - lo).double()[:, None]
    mean = (csum[hi] - csum[lo]) / count
    var = ((csq[hi] - csq[lo]) / count - mean ** 2).clamp_min(0)
    return ((diff.double() - mean) / var.sqrt().clamp_min(1e-6)).float()


def sequence_scores(enhanced: torch.Tensor, ds: int,
                    velocities: tuple[float, ...] = VELOCITIES) -> torch.Tensor:
    """
    (M, Q - ds + 1) best line score of every map frame for every query window of ``ds``.

    Column q is the query window ending at query frame q + ds - 1.
    """
    m, n_query = enhanced.shape
    if n_query < ds:
        raise ConfigError(f'the query traverse has {n_query} frames, fewer than one SeqSLAM '
                          f'sequence of {ds}')
    steps = torch.arange(ds)
    cols = torch.arange(ds - 1, n_query)[:, None] - steps[None, :]  # (Q', ds)
    best = torch.full((m, cols.shape[0]), float('inf'))
    for v in velocities:
        rows = (torch.arange(m)[:, None] - torch.round(v * steps)[None, :].long()).clamp(min=0)
        score = torch.zeros_like(best)
        for t in range(ds):
            score += enhanced[rows[:, t]][:, cols[:, t]]
        best = torch.minimum(best, score / ds)
    return best


class SeqSlam(Method):
    """SeqSLAM matcher over the stored RGB thumbnails (needs no backbone features)."""

    name = 'seqslam'
    has_descriptor = False
    needs = frozenset({'thumbs'})
    whole_traverse = frozenset({'thumbs'})

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict,
                 velocities: tuple[float, ...] = VELOCITIES,
                 window: int = CONTRAST_WINDOW) -> None:
        """Keep the velocity range and contrast-enhancement window."""
        super().__init__(cfg, calibration_meta)
        self.velocities = tuple(float(v) for v in velocities)
        self.window = int(window)

    def describe(self) -> dict:
        """Compatibility keys, plus the image size, patch and velocity range."""
        return {**super().describe(), 'image_size': list(IMAGE_SIZE), 'patch': PATCH,
                'velocities': list(self.velocities), 'contrast_window': self.window}

    def size_label(self, seq_len: int) -> str:
        """Descriptor size: L patch-normalised 64 x 32 frames."""
        return f'{seq_len} x {IMAGE_SIZE[1]} x {IMAGE_SIZE[0]}'

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, L * 2048) patch-normalised frames of each window (what SeqSLAM compares)."""
        w, length = batch.thumbs.shape[:2]
        frames = patch_normalise(batch.thumbs.reshape((w * length,) + batch.thumbs.shape[2:]))
        return frames.reshape(w, -1)

    def rank(self, map_feats: TraverseFeatures, query_feats: TraverseFeatures, map_len: int,
             query_len: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Score every map window's last frame against every query window; keep the k best."""
        if len(map_feats) < map_len:
            raise ConfigError(f'the map has {len(map_feats)} frames, fewer than one window of '
                              f'{map_len}')
        enhanced = enhance_contrast(difference_matrix(patch_normalise(map_feats.thumbs),
                                                      patch_normalise(query_feats.thumbs)),
                                    self.window)
        scores = sequence_scores(enhanced, query_len, self.velocities)[map_len - 1:].T
        values, indices = torch.topk(scores, min(k, scores.shape[1]), dim=1, largest=False)
        return values.numpy(), indices.numpy().astype(np.int64)
