"""The shared neuron encoder E (six 1-D convolutions + three linear layers) and the head W.

E maps one neuron's normalised b-bin histogram to an h-dimensional code (paper III-B, h = 4)
and L2-normalises it; the same weights serve every neuron, so a window's descriptor is E applied
to a (neurons, bins) batch and concatenated. W (linear N*h -> d) is only used for training and
for the VDNA-PR_W variant.

Input channels. E sees two views of the histogram: ``sqrt(p)`` (a Hellinger embedding: the
mass of ReLU layers piles up in the bin of 0, and the square root lifts the small masses that
tell places apart) and the cumulative distribution (1-D EMD is the L1 distance between CDFs, so
the quantile/EMD geometry is one linear layer away). Both are fixed functions of the histogram.

Why these sizes (budget: encoding all 9216 ViT-B neurons of a window <= 10 % of one ViT-B/14
224-px forward, ~0.7 s here, i.e. <= 70 ms for 9216 neurons, ~7.6 us per neuron on 2 cores).
Small 1-D convolutions run at a few GFLOP/s on a CPU, so E must stay near 0.1 MFLOP per neuron:

* conv1 patchifies: kernel = stride = ceil(b / 20), so any bin count (100 here, 500 in the
  paper) becomes 20 positions after one layer, and the cost of everything after it does not
  grow with b. A strided, non-overlapping first layer loses nothing a learned linear map of
  each bin group could keep, and the conv layers after it mix neighbouring groups.
* conv2..conv6: kernel 3 (the smallest that mixes neighbours), strides 1, 2, 1, 2, 1 so that
  the receptive field covers the whole histogram (20 -> 10 -> 5 positions) while widths grow
  8 -> 16 -> 16 -> 32 -> 32 -> 32; the width doubles where the length halves, as in most CNNs,
  which keeps the per-layer cost flat (~15 kMAC each).
* linear 32*5 -> 64 -> 32 -> h. About 70 kMAC per neuron in total, 0.65 GMAC per 9216 neurons.
  ``bench/bench_encoder.py`` measures E against the ViT-B forward side by side.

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
        # the first layer patchifies: the input is right-padded to whole patches
        out_ch, kernel, stride = layers[0]
        if kernel != stride:
            raise ConfigError(f'encoder: the first conv layer must patchify (kernel == stride), '
                              f'got kernel {kernel} and stride {stride}')
        self.patch = kernel
        self.positions = math.ceil(self.bins / kernel)
        convs = [nn.Conv1d(2, out_ch, kernel, stride)]
        self._shapes = []  # (channels, length) entering conv layers 2..6
        in_ch, length = out_ch, self.positions
        for out_ch, kernel, stride in layers[1:]:
            self._shapes.append((in_ch, length))
            convs.append(nn.Conv1d(in_ch, out_ch, kernel, stride, kernel // 2))
            length = (length + 2 * (kernel // 2) - kernel) // stride + 1
            if length < 1:
                raise ConfigError(f'encoder: the conv layers shrink {bins} bins to nothing; '
                                  'use smaller strides or kernels')
            in_ch = out_ch
        self.convs = nn.ModuleList(convs)
        h1, h2 = cfg.hidden
        self.linears = nn.ModuleList([nn.Linear(in_ch * length, h1), nn.Linear(h1, h2),
                                      nn.Linear(h2, self.code_dim)])

    def inputs(self, hist: torch.Tensor) -> torch.Tensor:
        """(rows * positions, 2 * patch) patches of the two input views (sqrt and CDF)."""
        hist = hist.clamp_min(0)
        cdf = torch.cumsum(hist, dim=-1)
        pad = self.positions * self.patch - self.bins
        if pad:
            # the CDF stays at its final value past the range, the density at 0
            hist = nn.functional.pad(hist, (0, pad))
            cdf = torch.cat([cdf, cdf[:, -1:].expand(-1, pad)], dim=1)
        x = torch.stack([hist.sqrt(), cdf], dim=1)  # (rows, 2, positions * patch)
        x = x.view(-1, 2, self.positions, self.patch).transpose(1, 2)
        return x.reshape(-1, 2 * self.patch)

    def unrolled(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Conv layers 2..6 as dense (in, out) matrices + biases on flattened activations.

        Small 1-D convolutions run ~5x slower than one matrix product on a CPU; at these
        lengths (<= 20) the unrolled matrix is small (160 x 160 with the defaults), so E costs
        a handful of GEMMs per chunk. Building the matrices is differentiable, so training
        updates the ordinary conv weights. Activations are laid out channel-major (c * L + l)
        except the first layer's output, which is position-major (l * C + c).
        """
        mats = []
        for i, (conv, (ch, length)) in enumerate(zip(self.convs[1:], self._shapes)):
            eye = torch.eye(ch * length, dtype=conv.weight.dtype)
            basis = eye.view(-1, length, ch).transpose(1, 2) if i == 0 \
                else eye.view(-1, ch, length)
            dense = nn.functional.conv1d(basis, conv.weight, None, conv.stride, conv.padding)
            out_len = dense.shape[-1]
            mats.append((dense.reshape(ch * length, -1),
                         conv.bias.repeat_interleave(out_len)))
        return mats

    def _run(self, flat: torch.Tensor, mats: list) -> torch.Tensor:
        first = self.convs[0]
        weight = first.weight.reshape(first.out_channels, -1).t()
        x = torch.addmm(first.bias, self.inputs(flat), weight).relu_()
        x = x.view(flat.shape[0], -1)
        for dense, bias in mats:
            x = torch.addmm(bias, x, dense).relu_()
        for i, lin in enumerate(self.linears):
            x = nn.functional.linear(x, lin.weight, lin.bias)
            if i < len(self.linears) - 1:
                x = x.relu_()
        return nn.functional.normalize(x, dim=-1)

    def _check(self, hist: torch.Tensor) -> None:
        if hist.shape[-1] != self.bins:
            raise ConfigError(f'encoder expects {self.bins}-bin histograms, got '
                              f'{hist.shape[-1]} bins')

    def forward(self, hist: torch.Tensor) -> torch.Tensor:
        """Encode (..., bins) histograms (each summing to 1) into unit (..., h) codes."""
        self._check(hist)
        flat = hist.reshape(-1, self.bins).float()
        return self._run(flat, self.unrolled()).reshape(*hist.shape[:-1], self.code_dim)

    @torch.no_grad()
    def encode(self, hist: torch.Tensor, chunk: int = ENCODE_CHUNK) -> torch.Tensor:
        """Inference over any number of histograms, chunked to bound memory."""
        self._check(hist)
        flat = hist.reshape(-1, self.bins).float()
        mats = self.unrolled()
        out = [self._run(flat[i:i + chunk], mats) for i in range(0, flat.shape[0], chunk)]
        return torch.cat(out).reshape(*hist.shape[:-1], self.code_dim)

    def reference_forward(self, hist: torch.Tensor) -> torch.Tensor:
        """The same function computed with ordinary Conv1d calls (for tests)."""
        flat = hist.reshape(-1, self.bins).float()
        x = self.inputs(flat).view(flat.shape[0], self.positions, 2, self.patch)
        x = x.permute(0, 2, 1, 3).reshape(flat.shape[0], 2, -1)
        for conv in self.convs:
            x = conv(x).relu()
        x = x.flatten(1)
        for i, lin in enumerate(self.linears):
            x = lin(x)
            if i < len(self.linears) - 1:
                x = x.relu()
        return nn.functional.normalize(x, dim=-1).reshape(*hist.shape[:-1], self.code_dim)


class TrainingHead(nn.Module):
    """W: concatenated codes (windows, N, h) -> (windows, d), L2-normalised."""

    def __init__(self, n_neurons: int, code_dim: int = 4, out_dim: int = 128) -> None:
        super().__init__()
        self.n_neurons, self.code_dim, self.out_dim = int(n_neurons), int(code_dim), int(out_dim)
        weight = torch.empty(out_dim, n_neurons, code_dim)
        nn.init.normal_(weight, std=1.0 / math.sqrt(n_neurons * code_dim))
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(torch.zeros(out_dim))

    def forward(self, codes: torch.Tensor, neurons: torch.Tensor | None = None) -> torch.Tensor:
        """Project codes of all neurons, or of the subset ``neurons`` (W's matching columns).

        A subset's projection is rescaled by N / |subset|, the unbiased estimate of the full
        sum; after the final L2 normalisation only the bias feels that scale.
        """
        weight = self.weight if neurons is None else self.weight[:, neurons]
        if codes.shape[-2:] != weight.shape[1:]:
            raise ConfigError(f'head W expects codes of {weight.shape[1]} neurons x '
                              f'{weight.shape[2]}, got {tuple(codes.shape[-2:])}')
        scale = 1.0 if neurons is None else self.n_neurons / weight.shape[1]
        out = torch.einsum('wnh,dnh->wd', codes, weight) * scale + self.bias
        return nn.functional.normalize(out, dim=-1)


def code_descriptor(codes: torch.Tensor) -> torch.Tensor:
    """Flatten (windows, N, h) unit codes into (windows, N*h) unit-norm descriptors."""
    return codes.flatten(1) / math.sqrt(codes.shape[1])


def count_parameters(modules: Sequence[nn.Module]) -> int:
    """Trainable parameters of some modules."""
    return sum(p.numel() for m in modules for p in m.parameters() if p.requires_grad)
