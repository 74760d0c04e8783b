"""
The shared neuron encoder E (six 1-D convolutions + three linear layers) and the head W.

E maps one neuron's normalised b-bin histogram to an h-dimensional code (paper III-B, h = 4)
and L2-normalises it; the same weights serve every neuron, so a window's descriptor is E applied
to a (neurons, bins) batch and concatenated. W (linear N*h -> d) is only used for training and
for the VDNA-PR_W variant.

Input channels. E sees two views of the histogram: ``sqrt(p)`` (a Hellinger embedding: the
mass of ReLU layers piles up in the bin of 0, and the square root lifts the small masses that
tell places apart) and the cumulative distribution (1-D EMD is the L1 distance between CDFs, so
the quantile/EMD geometry is one linear layer away). Both are fixed functions of the histogram.

Why these sizes (budget: encoding all 9216 ViT-B neurons of one window <= 10 % of one
ViT-B/14 224-px forward on this 2-core CPU; ``bench/bench_encoder.py`` times both interleaved).
On this CPU small 1-D convolutions (``Conv1d`` with 4-32 channels) run ~4x slower than one
matrix product of the same work, and each elementwise pass over the activations costs about as
much as the arithmetic, so E is sized by the floats it touches per neuron (~590):

* conv1 patchifies: kernel = stride = ceil(b / 20), so any bin count (100 here, 500 in the
  paper) becomes 20 positions after one layer and nothing after it grows with b. A
  non-overlapping first layer is a learned linear map of each bin group; the layers after it
  mix neighbouring groups.
* conv2..conv6: kernel 3 (the smallest that mixes neighbours), strides 2, 2, 1, 1, 1 so that
  the receptive field spans the whole histogram (20 -> 10 -> 5 positions), widths
  4 -> 8 -> 8 -> 16 -> 16 -> 16 (80, 80, 40, 80, 80, 80 activations per neuron).
* linear 16*5 -> 32 -> 16 -> h. 5.5 k parameters in all.
* Execution: each conv layer is unrolled into a dense matrix (scattered from its weights, so
  gradients still reach ordinary conv weights; cached between inference calls) and E runs as
  nine GEMMs, ~45 kMAC per neuron, ~0.4 GMAC per 9216-neuron window. The first layer folds the
  CDF view into its weights (the CDF is linear in the histogram), so the only input pass is one
  sqrt. A first design with widths 8 -> 16 -> 16 -> 32 -> 32 -> 32 (21.6 k parameters, ~172
  kMAC) measured 13-15 % of the forward and was cut down to this one.

Layers are conv + ReLU without normalisation layers: batch statistics across neurons would make
one neuron's code depend on the others, and the input views are already scaled to [0, 1].
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from vdna_pr_ros.config import EncoderConfig
from vdna_pr_ros.errors import ConfigError

#: Positions after the patchifying first layer when its kernel is left on auto (0).
PATCH_POSITIONS = 20
#: Rows (window x neuron histograms) pushed through E at once; bounds peak memory.
ENCODE_CHUNK = 32768


def resolve_convs(bins: int, cfg: EncoderConfig) -> list[tuple[int, int, int]]:
    """(out_channels, kernel, stride) of each conv layer, with the auto first layer resolved."""
    if not (len(cfg.channels) == len(cfg.kernels) == len(cfg.strides) == 6):
        raise ConfigError(
            f'encoder: channels {cfg.channels!r}, kernels {cfg.kernels!r} and strides '
            f'{cfg.strides!r} must each list six conv layers (paper III-B)')
    kernels, strides = list(cfg.kernels), list(cfg.strides)
    if kernels[0] == 0:
        kernels[0] = math.ceil(bins / PATCH_POSITIONS)
    if strides[0] == 0:
        strides[0] = kernels[0]
    if min(kernels) < 1 or min(strides) < 1 or min(cfg.channels) < 1:
        raise ConfigError(f'encoder: kernels {kernels!r}, strides {strides!r} and channels '
                          f'{cfg.channels!r} must be positive (0 only as the first kernel)')
    return list(zip(cfg.channels, kernels, strides))


def _scatter_index(weight_shape, stride: int, pad: int, ch: int, length: int):
    """Where each weight of a conv lands in its unrolled (ch*L_in, out*L_out) matrix."""
    out_ch, _, kernel = weight_shape
    out_len = (length + 2 * pad - kernel) // stride + 1
    co, ci, k, lo = torch.meshgrid(torch.arange(out_ch), torch.arange(ch), torch.arange(kernel),
                                   torch.arange(out_len), indexing='ij')
    li = lo * stride + k - pad
    ok = (li >= 0) & (li < length)  # taps on the zero padding contribute nothing
    co, ci, k, lo, li = co[ok], ci[ok], k[ok], lo[ok], li[ok]
    n_out = out_ch * out_len
    flat = (ci * length + li) * n_out + co * out_len + lo
    return flat, (co * ch + ci) * kernel + k, ch * length, n_out, out_len


class NeuronEncoder(nn.Module):
    """E: (..., bins) normalised histograms -> (..., h) L2-normalised codes."""

    def __init__(self, bins: int, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or EncoderConfig()
        if bins < 2:
            raise ConfigError(f'encoder: bins must be >= 2, got {bins!r}')
        if len(cfg.hidden) != 2:
            raise ConfigError(f'encoder: hidden {cfg.hidden!r} must list two sizes (the first '
                              'two of the three linear layers)')
        self.bins = int(bins)
        self.code_dim = int(cfg.code_dim)
        layers = resolve_convs(self.bins, cfg)
        out_ch, kernel, stride = layers[0]
        if kernel != stride:
            raise ConfigError(f'encoder: the first conv layer must patchify (kernel == stride), '
                              f'got kernel {kernel} and stride {stride}')
        self.patch = kernel
        self.padded = math.ceil(self.bins / kernel) * kernel  # right-padded to whole patches
        convs, self._shapes = [], []
        in_ch, length = 2, self.padded
        for i, (out_ch, kernel, stride) in enumerate(layers):
            self._shapes.append((in_ch, length))
            pad = 0 if i == 0 else kernel // 2
            convs.append(nn.Conv1d(in_ch, out_ch, kernel, stride, pad))
            length = (length + 2 * pad - kernel) // stride + 1  # >= 1: 'same' padding
            in_ch = out_ch
        self.convs = nn.ModuleList(convs)
        h1, h2 = cfg.hidden
        self.linears = nn.ModuleList([nn.Linear(in_ch * length, h1), nn.Linear(h1, h2),
                                      nn.Linear(h2, self.code_dim)])
        self._init_weights()
        # cdf_padded = hist @ cumulative: the CDF (continued at its final value over the
        # padding) is linear in the histogram, so the first layer folds it into its weights
        idx = torch.arange(self.padded)
        self.register_buffer('_cumulative', (torch.arange(self.bins)[:, None] <= idx[None, :])
                             .float(), persistent=False)
        self._index = [_scatter_index(c.weight.shape, c.stride[0], c.padding[0], *shape)
                       for c, shape in zip(self.convs, self._shapes)]

    def _init_weights(self) -> None:
        # He init keeps the activations' scale through nine ReLU layers; PyTorch's default
        # shrinks them so much that every histogram gets the same code (collapse)
        for module in list(self.convs) + list(self.linears):
            nn.init.kaiming_normal_(module.weight, nonlinearity='relu')
            nn.init.zeros_(module.bias)

    def unrolled(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """
        Return the six conv layers as dense (in, out) matrices + biases on flat inputs.

        Small 1-D convolutions run several times slower than one matrix product on a CPU; at
        these lengths (<= 20 positions) each unrolled matrix is small, so E is nine GEMMs.
        The matrices are scattered from the conv weights (differentiable), so training
        updates ordinary conv weights. Activations are channel-major (c * L + l). The first
        matrix takes ``[sqrt(p), p]`` (2 * bins): its CDF rows are folded through the
        cumulative-sum matrix.
        """
        mats = []
        for conv, (flat, w_idx, n_in, n_out, out_len) in zip(self.convs, self._index):
            dense = torch.zeros(n_in * n_out, dtype=conv.weight.dtype)
            dense = dense.index_add(0, flat, conv.weight.reshape(-1)[w_idx]).view(n_in, n_out)
            mats.append((dense, conv.bias.repeat_interleave(out_len)))
        first, bias = mats[0]
        sqrt_rows = first[:self.bins]  # padded positions hold sqrt(0) = 0
        cdf_rows = self._cumulative @ first[self.padded:]
        mats[0] = (torch.cat([sqrt_rows, cdf_rows]), bias)
        return mats

    def _run(self, flat: torch.Tensor, mats: list) -> torch.Tensor:
        (first, bias), rest = mats[0], mats[1:]
        x = torch.addmm(bias, flat.sqrt(), first[:self.bins])
        x = x.addmm_(flat, first[self.bins:]).relu_()
        for dense, bias in rest:
            x = torch.addmm(bias, x, dense).relu_()
        for i, lin in enumerate(self.linears):
            x = nn.functional.linear(x, lin.weight, lin.bias)
            if i < len(self.linears) - 1:
                x = x.relu_()
        return nn.functional.normalize(x, dim=-1)

    def _flat(self, hist: torch.Tensor) -> torch.Tensor:
        if hist.shape[-1] != self.bins:
            raise ConfigError(f'encoder expects {self.bins}-bin histograms, got '
                              f'{hist.shape[-1]} bins')
        return hist.reshape(-1, self.bins).float().clamp_min(0)

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        """Encode (..., bins) histograms (each summing to 1) into unit (..., h) codes."""
        flat = self._flat(hist)
        return self._run(flat, self.unrolled()).reshape(*hist.shape[:-1], self.code_dim)

    def _inference_mats(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        # rebuilt only when a weight changed (an optimiser step bumps its version)
        key = tuple((p.data_ptr(), p._version) for p in self.parameters())
        cached = self.__dict__.get('_mats_cache')
        if cached is None or cached[0] != key:
            cached = (key, [(m.detach(), b.detach()) for m, b in self.unrolled()])
            self.__dict__['_mats_cache'] = cached
        return cached[1]

    @torch.no_grad()
    def encode(self, hist: torch.Tensor, chunk: int = ENCODE_CHUNK) -> torch.Tensor:
        """Inference over any number of histograms, chunked to bound memory."""
        flat = self._flat(hist)
        mats = self._inference_mats()
        out = [self._run(flat[i:i + chunk], mats) for i in range(0, flat.shape[0], chunk)]
        return torch.cat(out).reshape(*hist.shape[:-1], self.code_dim)

    def reference_forward(self, hist: torch.Tensor) -> torch.Tensor:
        """Compute the same function with ordinary Conv1d calls (for tests)."""
        flat = self._flat(hist)
        pad = self.padded - self.bins
        cdf = torch.cumsum(flat, dim=-1)
        cdf = torch.cat([cdf, cdf[:, -1:].expand(-1, pad)], dim=1)
        x = torch.stack([nn.functional.pad(flat, (0, pad)).sqrt(), cdf], dim=1)
        for conv in self.convs:
            x = conv(x).relu()
        x = x.flatten(1)
        for i, lin in enumerate(self.linears):
            x = lin(x)
            if i < len(self.linears) - 1:
                x = x.relu()
        return nn.functional.normalize(x, dim=-1).reshape(*hist.shape[:-1], self.code_dim)


class TrainingHead(nn.Module):
    """
    W: concatenated codes (windows, N, h) -> (windows, d), L2-normalised.

    W has no bias: with one, a large bias maps every window to the same direction, a collapse
    the triplet loss with hard negatives otherwise finds within a few hundred steps.
    """

    def __init__(self, n_neurons: int, code_dim: int = 4, out_dim: int = 128) -> None:
        super().__init__()
        self.n_neurons, self.code_dim, self.out_dim = int(n_neurons), int(code_dim), int(out_dim)
        weight = torch.empty(out_dim, n_neurons, code_dim)
        nn.init.normal_(weight, std=1.0 / math.sqrt(n_neurons * code_dim))
        self.weight = nn.Parameter(weight)

    def forward(self, codes: torch.Tensor, neurons: torch.Tensor | None = None) -> torch.Tensor:
        """Project codes of all neurons, or of the subset ``neurons`` (W's matching columns)."""
        weight = self.weight if neurons is None else self.weight[:, neurons]
        if codes.shape[-2:] != weight.shape[1:]:
            raise ConfigError(f'head W expects codes of {weight.shape[1]} neurons x '
                              f'{weight.shape[2]}, got {tuple(codes.shape[-2:])}')
        out = torch.einsum('wnh,dnh->wd', codes, weight)
        return nn.functional.normalize(out, dim=-1)


def code_descriptor(codes: torch.Tensor) -> torch.Tensor:
    """Flatten (windows, N, h) unit codes into (windows, N*h) unit-norm descriptors."""
    return codes.flatten(1) / math.sqrt(codes.shape[1])


def count_parameters(modules: Sequence[nn.Module]) -> int:
    """Trainable parameters of some modules."""
    return sum(p.numel() for m in modules for p in m.parameters() if p.requires_grad)
