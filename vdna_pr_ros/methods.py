"""
Descriptor methods behind one registry: every ``--method`` of the tools and the node.

A method turns windows of per-frame features (see :mod:`vdna_pr_ros.features`) into
descriptors compared with L2, or (for matchers such as exact EMD or SeqSLAM) ranks map entries
for each query directly. Offline and streaming paths share :meth:`Method.describe_windows`, so a
map built by ``vdna-pr-map`` and a descriptor computed live by the node are the same numbers.

Each method declares what it reads (:attr:`Method.needs`, a subset of :data:`NEEDS`) and
whether it needs the whole traverse at once (:attr:`Method.whole_traverse`: a map fit such as
VLAD's k-means, or a matcher's ranking); the pipeline computes only that, so GAP never bins and
SeqSLAM never runs the backbone. :data:`METHODS` maps each name to a lazy builder, as
:mod:`vdna_pr_ros.backbones` does: nothing registers itself on import.
"""

from __future__ import annotations

import abc
import importlib
from typing import Callable

import numpy as np
import torch

from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.features.windows import describe_stream, iter_windows, WindowBatch
from vdna_pr_ros.maps.search import exact_knn
from vdna_pr_ros.vdna.distances import emd_matrix
from vdna_pr_ros.vdna.histogram import normalise
from vdna_pr_ros.vdna.quantiles import quantile_codes_from_counts
from vdna_pr_ros.vdna.selection import select_neurons

#: What a method may read per frame: histogram counts, pooled (mean) activations, the local
#: features of one layer, RGB thumbnails.
NEEDS = frozenset({'counts', 'pooled', 'local', 'thumbs'})


class Method(abc.ABC):
    """A place descriptor (or matcher) over windows of frames."""

    name: str = ''
    #: Per-frame features the method reads (a subset of :data:`NEEDS`).
    needs: frozenset = frozenset({'counts'})
    #: Per-frame features it needs over the whole traverse at once (map fit, matcher ranking);
    #: they are read from an on-disk memory-mapped cache, never held in RAM.
    whole_traverse: frozenset = frozenset()
    #: Layer whose local features the method needs (VLAD); None when it needs none.
    local_layer: str | None = None
    #: Whether the method yields vectors for a FAISS map (False for pure matchers).
    has_descriptor: bool = True

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict) -> None:
        self.cfg = cfg
        self.calib = calibration_meta
        self.neurons = select_neurons(cfg.selection, calibration_meta['layer_names'],
                                      calibration_meta['neurons_per_layer'])

    @classmethod
    def create(cls, cfg: DescriptorConfig, calibration_meta: dict) -> 'Method':
        """Build the method (a subclass may return another one, e.g. a fallback)."""
        return cls(cfg, calibration_meta)

    def selected(self, per_neuron: torch.Tensor) -> torch.Tensor:
        """Return the selected neurons of a (W, N, ...) tensor (no copy when all are)."""
        if self.neurons.numel() == per_neuron.shape[1]:
            return per_neuron
        return per_neuron[:, self.neurons]

    def describe(self) -> dict:
        """Return what a map must record to be searchable with this method."""
        return {'method': self.name, 'selection': self.cfg.selection,
                'calibration_id': self.calib['calibration_id'],
                'backbone_id': self.calib['backbone_id'], 'bins': self.calib['bins']}

    def fit(self, map_feats: TraverseFeatures) -> None:
        """Adapt to the map traverse (VLAD centres); most methods need nothing."""

    @abc.abstractmethod
    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, D) float32 descriptors of a batch of windows."""

    def window_descriptors(self, feats: TraverseFeatures, seq_len: int) -> np.ndarray:
        """(windows, D) float32 descriptors of every window of a traverse (streamed)."""
        return describe_stream(feats.iter_batches(self.needs), self, seq_len).descriptors

    def size_label(self, seq_len: int) -> str | None:
        """Descriptor size per window as the paper writes it; None: the vector's length."""
        return None

    def column_slice(self) -> tuple[DescriptorConfig, np.ndarray, float] | None:
        """
        ``(cfg, columns, scale)`` when this descriptor is ``scale`` x columns of ``cfg``'s.

        Lets a benchmark describe every neuron selection from one all-neuron descriptor;
        None (the default) when there is no such relation.
        """
        return None

    def rank(self, map_feats: TraverseFeatures, query_feats: TraverseFeatures, map_len: int,
             query_len: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, indices) of the k nearest map windows for each query window."""
        return exact_knn(self.window_descriptors(map_feats, map_len),
                         self.window_descriptors(query_feats, query_len), k)


class QuantileVdna(Method):
    """Training-free VDNA: k quantiles of each selected neuron's window histogram."""

    name = 'vdna-quantile'

    def describe(self) -> dict:
        """Compatibility keys, plus the number of quantiles."""
        return {**super().describe(), 'quantiles': self.cfg.quantiles}

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """Flattened (W, N_sel * k) quantile codes."""
        return self.from_codes(quantile_codes_from_counts(batch.counts, self.cfg.quantiles))

    def from_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """(W, N_sel * k) descriptors of all neurons' (W, N, k) quantile codes."""
        codes = self.selected(codes)
        # scaled so that squared L2 / (N k) is the mean squared quantile difference
        return codes.flatten(1) / np.sqrt(codes.shape[1])

    def size_label(self, seq_len: int) -> str:
        """N_sel x k."""
        return f'{self.neurons.numel()} x {self.cfg.quantiles}'

    def column_slice(self) -> tuple[DescriptorConfig, np.ndarray, float] | None:
        """Each neuron's codes are independent: a selection is columns of the all-neuron code."""
        q = self.cfg.quantiles
        n_all = int(sum(self.calib['neurons_per_layer']))
        if self.neurons.numel() == n_all:
            return None
        cols = (self.neurons[:, None] * q + torch.arange(q)).flatten().numpy()
        return (DescriptorConfig(**{**self.cfg.__dict__, 'selection': 'all'}), cols,
                float(np.sqrt(n_all / self.neurons.numel())))


class ExactEmd(Method):
    """Exact mean 1-D EMD between full window VDNAs (slow reference matcher)."""

    name = 'vdna-emd'
    has_descriptor = False
    whole_traverse = frozenset({'counts'})

    def size_label(self, seq_len: int) -> str:
        """N_sel x bins."""
        return f'{self.neurons.numel()} x {self.calib["bins"]}'

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """Full normalised histograms of the selected neurons, (W, N_sel, B)."""
        return normalise(batch.counts[:, self.neurons])

    def rank(self, map_feats, query_feats, map_len, query_len, k):
        """Brute-force EMD matrix, a chunk of map windows at a time (map read from disk)."""
        dist = torch.cat([
            torch.cat([emd_matrix(self.describe_windows(q), self.describe_windows(m))
                       for m in iter_windows(map_feats, map_len)], dim=1)
            for q in iter_windows(query_feats, query_len)])
        k = min(k, dist.shape[1])
        values, indices = torch.topk(dist, k, dim=1, largest=False)
        return values.numpy(), indices.numpy().astype(np.int64)


class GlobalAvgPool(Method):
    """
    Mean over positions of the last selected layer, averaged over the window's frames.

    With ``--seq-len 1`` this is the single-frame GAP reference; with L > 1 its sequence mean.
    """

    name = 'gap'
    needs = frozenset({'pooled'})

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict) -> None:
        if cfg.selection == 'all':
            cfg = DescriptorConfig(**{**cfg.__dict__, 'selection': '-1'})
        super().__init__(cfg, calibration_meta)

    def size_label(self, seq_len: int) -> str:
        """N_sel (one pooled value per neuron)."""
        return f'{self.neurons.numel()}'

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """L2-normalised window mean of the pooled activations."""
        desc = batch.pooled[:, :, self.neurons].mean(dim=1)
        return torch.nn.functional.normalize(desc, dim=1)


def _lazy(module: str, name: str) -> Callable[[], type]:
    # Import on first use: encoders and baselines pull in faiss, cv2 and checkpoints.
    return lambda: getattr(importlib.import_module(module), name)


#: name -> lazy builder of the method's class; every ``--method`` is listed here.
METHODS: dict[str, Callable[[], type]] = {
    QuantileVdna.name: lambda: QuantileVdna,
    ExactEmd.name: lambda: ExactEmd,
    GlobalAvgPool.name: lambda: GlobalAvgPool,
    'vdna-pr': _lazy('vdna_pr_ros.encoder.method', 'VdnaPr'),
    'vdna-pr-w': _lazy('vdna_pr_ros.encoder.method', 'VdnaPrW'),
    'seqvlad-calib': _lazy('vdna_pr_ros.baselines.vlad', 'SeqVladCalib'),
    'seqvlad-frozen': _lazy('vdna_pr_ros.baselines.vlad', 'SeqVladFrozen'),
    'seqslam': _lazy('vdna_pr_ros.baselines.seqslam', 'SeqSlam'),
}


def method_class(name: str) -> type:
    """Return the class of method ``name``; unknown or unloadable names are errors naming it."""
    try:
        builder = METHODS[name]
    except KeyError:
        raise ConfigError(f'unknown method {name!r}; choose one of {sorted(METHODS)}') from None
    try:
        return builder()
    except ImportError as err:
        raise ConfigError(f'method {name!r} cannot be loaded: {err}') from err


def build_method(cfg: DescriptorConfig, calibration_meta: dict) -> Method:
    """Build the method ``cfg.method`` names, listing valid names when unknown."""
    return method_class(cfg.method).create(cfg, calibration_meta)
