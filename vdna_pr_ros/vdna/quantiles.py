"""
Training-free quantile codes: each neuron's histogram summarised by k quantiles.

The 1-D EMD equals the L1 distance between quantile functions, so the mean absolute difference of
k evenly spaced quantiles approximates it and becomes exact as k grows. Quantiles are expressed in
the normalised [-1, 1] calibrated range, with linear interpolation inside a bin.
"""

from __future__ import annotations

import torch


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


def quantile_emd(codes_a: torch.Tensor, codes_b: torch.Tensor) -> torch.Tensor:
    """Approximate per-neuron EMD from quantile codes (in the same units as exact EMD)."""
    return (codes_a - codes_b).abs().mean(dim=-1)
