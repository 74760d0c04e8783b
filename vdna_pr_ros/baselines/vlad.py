"""
SeqVLAD baselines over the local features of all L frames of a window, as one set.

``seqvlad-calib`` is AnyLoc-style hard-assignment VLAD: K = 64 centres from k-means on the
map's own local features (:meth:`SeqVladCalib.fit`), every position of every frame of the
window assigned to its nearest centre, residuals summed per centre, intra-normalised (each
centre's block to unit L2) and finally L2-normalised. No training.

``seqvlad-frozen`` is NetVLAD (soft assignment, trainable centres and assignment weights) on
the same frozen-backbone layer, loaded from a checkpoint written by
:func:`save_seqvlad_checkpoint` (see :mod:`vdna_pr_ros.baselines.seqvlad_train`).

Local features are L2-normalised per position first, so that assignment by L2 distance is
assignment by cosine similarity (as in AnyLoc and NetVLAD). The layer is the descriptor
selection resolved to one layer (``all`` = the last layer). A layer without spatial positions
(one position per frame) cannot give a set of local features: VLAD is then not applicable.
"""

from __future__ import annotations

import hashlib
import logging

import faiss
import numpy as np
import torch
from torch import nn

from vdna_pr_ros.artefacts import load_artefact, require_match, save_artefact
from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError, DatasetError
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.features.windows import WindowBatch
from vdna_pr_ros.methods import Method
from vdna_pr_ros.vdna.selection import selected_layers

LOG = logging.getLogger(__name__)

#: Number of VLAD centres (the paper's K).
CLUSTERS = 64
#: Most local features fed to k-means (evenly spaced over the map).
MAX_KMEANS_POINTS = 200_000
KMEANS_SEED = 1234
KMEANS_ITERATIONS = 25
SEQVLAD_KIND = 'seqvlad-checkpoint'
SEQVLAD_VERSION = 1


def resolve_vlad_layer(selection: str, layer_names: list[str]) -> str:
    """Return the one layer a VLAD method reads: ``all`` means the last layer."""
    if str(selection).strip() in ('', 'all'):
        return layer_names[-1]
    layers = selected_layers(selection, layer_names)
    if len(layers) != 1:
        raise ConfigError(
            f'VLAD aggregates the local features of one layer, but selection {selection!r} '
            f'names {len(layers)} layers {layers}; select one layer (e.g. -1 or a layer name)')
    return layers[0]


def local_sets(local: torch.Tensor) -> torch.Tensor:
    """(W, L, C, P) window local features -> (W, L * P, C) float32, unit L2 per position."""
    w, length, c, p = local.shape
    x = local.float().permute(0, 1, 3, 2).reshape(w, length * p, c)
    return nn.functional.normalize(x, dim=-1)


def hard_assign(x: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Index of the nearest centre (L2) of each feature: (..., S, C) -> (..., S) int64."""
    # argmin ||x - c||^2 = argmax (x.c - ||c||^2 / 2); ||x||^2 is the same for every centre.
    score = x @ centres.T - 0.5 * (centres * centres).sum(dim=1)
    return score.argmax(dim=-1)


def vlad_aggregate(x: torch.Tensor, weights: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """
    Weighted residual sums per centre, intra-normalised, flattened and L2-normalised.

    ``x`` (W, S, C) features, ``weights`` (W, S, K) assignments (one-hot or soft), ``centres``
    (K, C). Returns (W, K * C); a centre that no feature is assigned to gives a zero block.
    """
    agg = torch.einsum('wsk,wsc->wkc', weights, x) - weights.sum(dim=1)[..., None] * centres
    agg = nn.functional.normalize(agg, dim=-1)
    return nn.functional.normalize(agg.flatten(1), dim=1)


def hard_vlad(x: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Hard-assignment VLAD of (W, S, C) feature sets -> (W, K * C)."""
    onehot = nn.functional.one_hot(hard_assign(x, centres), centres.shape[0]).to(x.dtype)
    return vlad_aggregate(x, onehot, centres)


def require_local(feats: TraverseFeatures, layer: str, method: str) -> np.ndarray:
    """Return the (F, C, P) local features of ``layer``, or explain why VLAD cannot run."""
    source = feats.meta.get('source', 'the traverse')
    if feats.local is None or feats.meta.get('local_layer') != layer:
        raise ConfigError(
            f'{method} needs the local features of layer {layer!r}, but the features of '
            f'{source!r} hold {feats.meta.get("local_layer")!r}; extract them with '
            f'local_layer={layer!r}')
    if feats.local.shape[2] < 2:
        raise ConfigError(
            f'{method} is not applicable to layer {layer!r}: it has {feats.local.shape[2]} '
            'spatial position per frame, so there is no set of local features to aggregate; '
            'choose a convolutional or token layer')
    return feats.local


def sample_local(local: np.ndarray, max_points: int = MAX_KMEANS_POINTS) -> np.ndarray:
    """Evenly spaced frames' local features as (points, C) float32, unit L2 per point."""
    f, c, p = local.shape
    frames = np.unique(np.linspace(0, f - 1, max(1, min(f, max_points // p))).astype(np.int64))
    x = torch.from_numpy(np.asarray(local[frames], dtype=np.float32)).permute(0, 2, 1)
    return nn.functional.normalize(x.reshape(-1, c), dim=1).numpy()


def fit_centres(local: np.ndarray, clusters: int = CLUSTERS, seed: int = KMEANS_SEED,
                max_points: int = MAX_KMEANS_POINTS) -> torch.Tensor:
    """K-means centres (K, C) of a traverse's (F, C, P) local features (fixed seed)."""
    x = np.ascontiguousarray(sample_local(local, max_points))
    if x.shape[0] < clusters:
        raise DatasetError(f'k-means needs at least {clusters} local features, the map has '
                           f'{x.shape[0]}; use a longer map traverse')
    kmeans = faiss.Kmeans(x.shape[1], clusters, niter=KMEANS_ITERATIONS, seed=seed,
                          verbose=False, max_points_per_centroid=max(256, x.shape[0]))
    kmeans.train(x)
    return torch.from_numpy(np.ascontiguousarray(kmeans.centroids, dtype=np.float32))


def tensor_id(tensor: torch.Tensor) -> str:
    """Short content hash of a tensor (recorded by maps to check they match the centres)."""
    return hashlib.sha256(tensor.detach().float().numpy().tobytes()).hexdigest()[:16]


class _VladBase(Method):
    """Shared layer resolution, batch checks and descriptor-size label of the VLAD methods."""

    needs = frozenset({'local'})

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict,
                 clusters: int = CLUSTERS) -> None:
        """Resolve the layer and its feature size from the selection."""
        super().__init__(cfg, calibration_meta)
        names = list(calibration_meta['layer_names'])
        self.local_layer = resolve_vlad_layer(cfg.selection, names)
        self.channels = int(calibration_meta['neurons_per_layer'][names.index(self.local_layer)])
        self.clusters = int(clusters)

    def size_label(self, seq_len: int) -> str:
        """Descriptor size as the paper writes it: K x C."""
        return f'{self.clusters} x {self.channels}'

    def _sets(self, batch: WindowBatch) -> torch.Tensor:
        if batch.local is None:
            raise ConfigError(f'{self.name} needs the local features of layer '
                              f'{self.local_layer!r}; the window batch has none')
        if batch.local.shape[3] < 2:
            raise ConfigError(f'{self.name} is not applicable to layer {self.local_layer!r}: '
                              'it has one spatial position per frame')
        return local_sets(batch.local)


class SeqVladCalib(_VladBase):
    """Hard-assignment SeqVLAD with centres from k-means on the map (no training)."""

    name = 'seqvlad-calib'
    whole_traverse = frozenset({'local'})  # k-means on the whole map

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict,
                 clusters: int = CLUSTERS) -> None:
        """Start without centres; :meth:`fit` computes them on the map."""
        super().__init__(cfg, calibration_meta, clusters)
        self.centres: torch.Tensor | None = None

    def describe(self) -> dict:
        """Compatibility keys: layer, K and the identity of the centres."""
        return {**super().describe(), 'layer': self.local_layer, 'clusters': self.clusters,
                'centres_id': None if self.centres is None else tensor_id(self.centres)}

    def fit(self, map_feats: TraverseFeatures) -> None:
        """Run k-means (fixed seed) on every local feature of the map traverse."""
        local = require_local(map_feats, self.local_layer, self.name)
        self.centres = fit_centres(local, self.clusters)
        LOG.info('%s: %d centres on %s', self.name, self.clusters, self.local_layer)

    def state_dict(self) -> dict:
        """Tensors a map must store to describe new windows later (the centres)."""
        if self.centres is None:
            raise ConfigError(f'{self.name} has no centres yet: call fit() on the map first')
        return {'centres': self.centres}

    def load_state_dict(self, state: dict) -> None:
        """Restore centres saved by :meth:`state_dict`."""
        centres = state['centres']
        if tuple(centres.shape) != (self.clusters, self.channels):
            raise ConfigError(f'stored VLAD centres have shape {tuple(centres.shape)}, expected '
                              f'({self.clusters}, {self.channels}) for {self.local_layer!r}')
        self.centres = centres.float()

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, K * C) VLAD of each window's set of local features."""
        if self.centres is None:
            raise ConfigError(f'{self.name} has no centres: fit it on the map traverse first')
        return hard_vlad(self._sets(batch), self.centres)


class NetVlad(nn.Module):
    """NetVLAD layer: softmax assignment to K trainable centres, intra-norm, then L2."""

    def __init__(self, clusters: int, dim: int) -> None:
        """Create K x dim centres and the linear assignment (zeros until initialised)."""
        super().__init__()
        self.centres = nn.Parameter(torch.zeros(clusters, dim))
        self.assign = nn.Linear(dim, clusters)

    def init_from(self, centres: torch.Tensor, sample: torch.Tensor) -> float:
        """Initialise from k-means centres as NetVLAD does; return the chosen sharpness."""
        centres = centres.float()
        unit = nn.functional.normalize(centres, dim=1)
        top2 = torch.topk(sample.float() @ unit.T, 2, dim=1).values
        # Sharpness such that the nearest centre gets ~100x the weight of the second.
        alpha = float(-np.log(0.01) / (top2[:, 0] - top2[:, 1]).mean().clamp_min(1e-6))
        with torch.no_grad():
            self.centres.copy_(centres)
            self.assign.weight.copy_(alpha * unit)
            self.assign.bias.zero_()
        return alpha

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(W, S, C) unit-norm features -> (W, K * C) descriptors."""
        weights = torch.softmax(self.assign(x), dim=-1)
        return vlad_aggregate(x, weights, self.centres)


def save_seqvlad_checkpoint(path, model: NetVlad, meta: dict) -> None:
    """Write a trained NetVLAD head atomically with its backbone and layer."""
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    save_artefact(path, SEQVLAD_KIND, SEQVLAD_VERSION,
                  {'clusters': int(model.centres.shape[0]), 'dim': int(model.centres.shape[1]),
                   **meta}, state)


def load_seqvlad_checkpoint(path) -> tuple[NetVlad, dict]:
    """Read a checkpoint written by :func:`save_seqvlad_checkpoint`."""
    meta, state = load_artefact(path, SEQVLAD_KIND, SEQVLAD_VERSION)
    model = NetVlad(int(meta['clusters']), int(meta['dim']))
    model.load_state_dict(state)
    return model.eval(), meta


class SeqVladFrozen(_VladBase):
    """Trained NetVLAD SeqVLAD on the frozen backbone's chosen layer (needs a checkpoint)."""

    name = 'seqvlad-frozen'

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict) -> None:
        """Load ``cfg.checkpoint`` and check it against the backbone and layer."""
        if not cfg.checkpoint:
            raise ConfigError(
                'seqvlad-frozen needs a trained checkpoint (descriptor.checkpoint); train one '
                'with vdna_pr_ros.baselines.seqvlad_train.train_seqvlad or a vdna-pr-bench '
                'method entry with a train: section')
        model, meta = load_seqvlad_checkpoint(cfg.checkpoint)
        if str(cfg.selection).strip() in ('', 'all'):
            cfg = DescriptorConfig(**{**cfg.__dict__, 'selection': meta['layer']})
        super().__init__(cfg, calibration_meta, int(meta['clusters']))
        hint = f'{cfg.checkpoint} was trained for another backbone or layer; retrain it'
        require_match('seqvlad-frozen backbone', calibration_meta['backbone_id'],
                      meta['backbone_id'], hint)
        require_match('seqvlad-frozen layer', self.local_layer, meta['layer'], hint)
        require_match('seqvlad-frozen feature size', self.channels, int(meta['dim']), hint)
        self.model, self.meta = model, meta

    def describe(self) -> dict:
        """Compatibility keys, plus the checkpoint's layer and identity."""
        return {**super().describe(), 'layer': self.local_layer, 'clusters': self.clusters,
                'checkpoint_id': tensor_id(self.model.centres)}

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, K * C) NetVLAD of each window's set of local features."""
        with torch.inference_mode():
            return self.model(self._sets(batch))
