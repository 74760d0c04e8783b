"""
Training-free quantile codes: each neuron's histogram summarised by k quantiles.

The 1-D EMD equals the L1 distance between quantile functions, so the mean absolute difference of
k evenly spaced quantiles approximates it and becomes exact as k grows. Quantiles are expressed in
the normalised [-1, 1] calibrated range, with linear interpolation inside a bin.
"""

from __future__ import annotations

import numpy as np
import torch

from vdna_pr_ros.vdna import kernels
from vdna_pr_ros.vdna.histogram import normalise


def quantile_codes(hist: torch.Tensor, k: int = 4) -> torch.Tensor:
    """Return (..., neurons, k) quantiles at levels (i + 0.5) / k of normalised histograms."""
    bins = hist.shape[-1]
    flat = hist.reshape(-1, bins).float()
    cdf = torch.cumsum(flat, dim=-1)
    cdf = cdf / cdf[:, -1:].clamp_min(1e-12)
    levels = (torch.arange(k, dtype=torch.float32) + 0.5) / k
    levels = levels.expand(flat.shape[0], k).contiguous()
    idx = torch.searchsorted(cdf, levels).clamp_(max=bins - 1)
    below = torch.where(idx > 0, cdf.gather(1, (idx - 1).clamp_min(0)), torch.zeros_like(levels))
    mass = flat.gather(1, idx).clamp_min(1e-12)
    frac = ((levels - below) / mass).clamp_(0, 1)
    pos = (idx.float() + frac) / bins  # in [0, 1] of the calibrated range
    return (pos * 2 - 1).reshape(hist.shape[:-1] + (k,))


def quantile_codes_from_counts(counts: torch.Tensor, k: int = 4) -> torch.Tensor:
    """
    Return the same codes as :func:`quantile_codes` straight from integer window counts.

    One compiled pass per neuron (no normalised float copy, no cumsum / searchsorted
    passes), which is what keeps a live window's descriptor cheap next to the backbone.
    """
    if kernels.quantiles_from_counts is None:
        return quantile_codes(normalise(counts), k)
    bins = counts.shape[-1]
    flat = np.ascontiguousarray(counts.reshape(-1, bins).numpy())
    out = np.empty((flat.shape[0], k), np.float32)
    kernels.quantiles_from_counts(flat, k, out)
    return torch.from_numpy(out).reshape(counts.shape[:-1] + (k,))


def quantile_emd(codes_a: torch.Tensor, codes_b: torch.Tensor) -> torch.Tensor:
    """Approximate per-neuron EMD from quantile codes (in the same units as exact EMD)."""
    return (codes_a - codes_b).abs().mean(dim=-1)
