"""
Exact 1-D earth mover's distance between normalised histograms (the original VDNA metric).

For 1-D distributions on the same bins, EMD is the L1 distance between their CDFs times the bin
width. Bins span the calibrated range normalised to [-1, 1], so the bin width is 2 / bins.
"""

from __future__ import annotations

import torch


def emd_per_neuron(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """EMD of each neuron between (..., neurons, bins) normalised histograms -> (..., neurons)."""
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(f'histograms have {a.shape[-1]} and {b.shape[-1]} bins; they must match')
    bins = a.shape[-1]
    diff = torch.cumsum(a.float() - b.float(), dim=-1)
    return diff.abs().sum(dim=-1) * (2.0 / bins)


def emd(a: torch.Tensor, b: torch.Tensor, neurons: torch.Tensor | None = None) -> torch.Tensor:
    """Mean EMD over a neuron selection (index tensor; all neurons when None)."""
    per = emd_per_neuron(a, b)
    if neurons is not None:
        per = per[..., neurons]
    return per.mean(dim=-1)


def emd_matrix(queries: torch.Tensor, refs: torch.Tensor, neurons: torch.Tensor | None = None,
               chunk: int = 16) -> torch.Tensor:
    """
    (q, r) mean-EMD matrix between (q, N, B) and (r, N, B) histograms, chunked over queries.

    Uses CDFs once: EMD = mean over neurons of ||cdf_q - cdf_r||_1 * 2 / bins.
    """
    if neurons is not None:
        queries, refs = queries[:, neurons], refs[:, neurons]
    bins = queries.shape[-1]
    cq = torch.cumsum(queries.float(), dim=-1).flatten(1)
    cr = torch.cumsum(refs.float(), dim=-1).flatten(1)
    n_neurons = queries.shape[1]
    rows = [torch.cdist(cq[i:i + chunk], cr, p=1) for i in range(0, cq.shape[0], chunk)]
    return torch.cat(rows) * (2.0 / bins) / n_neurons
