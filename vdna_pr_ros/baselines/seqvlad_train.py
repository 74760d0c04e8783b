"""
Training of the ``seqvlad-frozen`` NetVLAD head with the project's mining.

The project's :class:`~vdna_pr_ros.training.trainer.Trainer` is built around the VDNA-PR
encoder (it reads window histograms and owns E and W), so it cannot host this model; this
module reuses its model-agnostic pieces instead: :class:`~vdna_pr_ros.training.windows.WindowSet`
numbering, :func:`~vdna_pr_ros.training.labels.make_labels` (positives within ``pos_frames``,
negatives beyond ``neg_frames``, across traverses) and
:class:`~vdna_pr_ros.training.mining.MiningCache` (the paper's cache schedule), with the same
:class:`~vdna_pr_ros.config.TrainConfig` fields and the same margin triplet loss on L2 distances
of the unit descriptors. There is no per-epoch validation: the last epoch is saved.

Frame i of every training traverse shows the same place.
"""

from __future__ import annotations

import logging
from pathlib import Path
import time

import numpy as np
import torch
from tqdm import tqdm

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.baselines.vlad import (
    CLUSTERS, fit_centres, local_sets, NetVlad, resolve_vlad_layer, sample_local,
    save_seqvlad_checkpoint)
from vdna_pr_ros.config import Config, TrainConfig
from vdna_pr_ros.errors import DatasetError, TrainingError
from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.pipeline.traverse import SourceSpec, traverse_features
from vdna_pr_ros.training.labels import make_labels
from vdna_pr_ros.training.mining import MiningCache
from vdna_pr_ros.training.windows import WindowSet

LOG = logging.getLogger(__name__)
#: Windows described at once while mining (bounds memory to chunk x L x P x C floats).
DESCRIBE_CHUNK = 32


def extract_local(backbone: Backbone, source: SourceSpec, layer: str,
                  batch_size: int = 8) -> np.ndarray:
    """(F, C, P) float16 local features of one layer, from the one traverse service."""
    encoder = FrameEncoder(backbone, None, layer, needs={'local'})
    return traverse_features(source, encoder, batch_size, progress=False).local


def _windows(local: np.ndarray, starts: np.ndarray, seq_len: int) -> torch.Tensor:
    idx = starts[:, None] + np.arange(seq_len)[None, :]
    return local_sets(torch.from_numpy(np.asarray(local[idx.ravel()]).reshape(
        (len(starts), seq_len) + local.shape[1:])))


def describe(model: NetVlad, local: np.ndarray, starts: np.ndarray, seq_len: int,
             grad: bool = False) -> torch.Tensor:
    """(len(starts), K * C) descriptors of the windows starting at ``starts``."""
    if grad:
        return model(_windows(local, starts, seq_len))
    with torch.no_grad():
        return torch.cat([model(_windows(local, starts[i:i + DESCRIBE_CHUNK], seq_len)).half()
                          for i in range(0, len(starts), DESCRIBE_CHUNK)])


def route_windows(lengths: list[int], seq_len: int) -> WindowSet:
    """Windows of frame-aligned traverses (place = last frame index); no histograms."""
    traverse, start = [], []
    for t, n in enumerate(lengths):
        if n < seq_len:
            raise DatasetError(f'training traverse {t} has {n} frames, fewer than one window '
                               f'of {seq_len}')
        traverse.append(np.full(n - seq_len + 1, t, dtype=np.int64))
        start.append(np.arange(n - seq_len + 1, dtype=np.int64))
    start = np.concatenate(start)
    # feats stays empty: the labels and the mining only use traverse, start and place
    return WindowSet([], seq_len, np.concatenate(traverse), start,
                     (start + seq_len - 1).astype(np.float64))


class LocalRoute:
    """Local features of the training traverses, described by window id."""

    def __init__(self, locals_: list[np.ndarray], seq_len: int) -> None:
        """Keep the local features and number their windows."""
        self.locals = locals_
        self.seq_len = seq_len
        self.windows = route_windows([len(x) for x in locals_], seq_len)

    def describe(self, model: NetVlad, ids: np.ndarray, grad: bool = False) -> torch.Tensor:
        """(len(ids), K * C) float32 descriptors of global window ids."""
        ids = np.asarray(ids, dtype=np.int64)
        out = None
        for t in np.unique(self.windows.traverse[ids]):
            rows = np.flatnonzero(self.windows.traverse[ids] == t)
            desc = describe(model, self.locals[t], self.windows.start[ids[rows]], self.seq_len,
                            grad).float()
            if out is None:
                out = desc.new_empty((ids.size, desc.shape[1]))
            out[torch.from_numpy(rows)] = desc
        return out


def _step(model: NetVlad, route: LocalRoute, opt: torch.optim.Optimizer, ids: np.ndarray,
          margin: float) -> np.ndarray:
    """One triplet batch (rows: query, positive, negatives...); per-triplet losses."""
    desc = route.describe(model, ids.ravel(), grad=True).view(*ids.shape, -1)
    d_pos = torch.linalg.vector_norm(desc[:, 0] - desc[:, 1], dim=-1)
    d_neg = torch.linalg.vector_norm(desc[:, :1] - desc[:, 2:], dim=-1)
    per = torch.relu(d_pos[:, None] - d_neg + margin).mean(dim=1)
    loss = per.mean()
    if not torch.isfinite(loss):
        raise TrainingError(f'seqvlad-frozen: the loss became {loss.item()!r}; lower train.lr')
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return per.detach().numpy().astype(np.float64)


def _epoch(model, route, labels, opt, cfg: TrainConfig, epoch: int, kept,
           started: float, progress: bool):
    """Mine and train one epoch; return (mean loss, hardest triplets kept, stop reason)."""
    cache = MiningCache(labels, cfg, np.random.default_rng([cfg.seed, epoch]))
    if kept is not None:
        cache.triplets = kept
    total = cfg.triplets_per_epoch or labels.queries.size
    done, losses, reason = 0, [], ''
    bar = tqdm(total=total, desc=f'seqvlad epoch {epoch}', unit='triplet', leave=False,
               disable=not progress)
    while done < total and not reason:
        model.eval()
        cache.refresh(lambda ids: route.describe(model, ids))
        model.train()
        for index in cache.batches(cfg.batch_triplets):
            index = index[:total - done]
            trip = cache.triplets.take(index)
            ids = np.concatenate([trip.query[:, None], trip.positive[:, None],
                                  trip.negatives], axis=1)
            per = _step(model, route, opt, ids, cfg.margin)
            cache.record(index, per)
            losses.append(per)
            done += len(index)
            bar.update(len(index))
            if cfg.max_minutes and time.monotonic() - started > cfg.max_minutes * 60:
                reason = f'time budget of {cfg.max_minutes:g} min reached in epoch {epoch}'
            if done >= total or reason:
                break
    bar.close()
    mean = float(np.concatenate(losses).mean()) if losses else float('nan')
    return mean, MiningCache.hardest(cache.triplets, cfg.keep_hardest), reason


def train_seqvlad(map_local: np.ndarray, query_local: np.ndarray, seq_len: int,
                  cfg: TrainConfig, clusters: int = CLUSTERS,
                  progress: bool = True) -> tuple[NetVlad, dict]:
    """Initialise NetVLAD from k-means on the map, then train it; return (model, history)."""
    torch.manual_seed(cfg.seed)
    route = LocalRoute([map_local, query_local], seq_len)
    labels = make_labels(route.windows, cfg.pos_frames, cfg.neg_frames)
    centres = fit_centres(map_local, clusters, seed=cfg.seed + 1)
    model = NetVlad(clusters, map_local.shape[1])
    alpha = model.init_from(centres, torch.from_numpy(sample_local(map_local, 20000)))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history = {'alpha': alpha, 'labels': labels.summary(), 'epochs': [], 'stop_reason': ''}
    kept, started = None, time.monotonic()
    for epoch in range(1, cfg.epochs + 1):
        loss, kept, reason = _epoch(model, route, labels, opt, cfg, epoch, kept, started,
                                    progress)
        history['epochs'].append({'epoch': epoch, 'loss': loss,
                                  'seconds': round(time.monotonic() - started, 1)})
        LOG.info('seqvlad epoch %d: mean triplet loss %.4f', epoch, loss)
        if reason:
            history['stop_reason'] = reason
            break
    history['stop_reason'] = history['stop_reason'] or f'completed {cfg.epochs} epochs'
    return model.eval(), history


def train_from_sources(backbone: Backbone, train, selection: str, config: Config,
                       out_path: str | Path) -> Path:
    """Extract a training route's local features, train, and save the checkpoint."""
    layer = resolve_vlad_layer(selection, list(backbone.layer_names))
    batch = config.backbone.batch_size
    map_local, query_local = (
        extract_local(backbone, SourceSpec(path, start_frame=train.start,
                                           stop_frame=train.stop), layer, batch)
        for path in (train.map, train.query))
    if map_local.shape[2] < 2:
        raise DatasetError(f'seqvlad-frozen is not applicable to layer {layer!r}: it has one '
                           'spatial position per frame')
    seq_len = config.vdna.seq_len
    model, history = train_seqvlad(map_local, query_local, seq_len, config.train)
    meta = {'backbone_id': backbone.backbone_id, 'layer': layer, 'seq_len': seq_len,
            'train_map': str(train.map), 'train_query': str(train.query),
            'frames': [train.start, train.stop], 'history': history,
            'train_config': dict(vars(config.train))}
    save_seqvlad_checkpoint(out_path, model, meta)
    return Path(out_path)
