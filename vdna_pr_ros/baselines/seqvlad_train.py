"""Training of the ``seqvlad-frozen`` NetVLAD head: triplets with hard-negative mining.

The project's trainer (:mod:`vdna_pr_ros.training`) trains the VDNA-PR encoder on window
histograms; this NetVLAD head works on local features instead, so it has this small loop with
the same recipe and the same :class:`~vdna_pr_ros.config.TrainConfig` fields: a cache of
``cache_queries`` query windows and up to ``cache_negatives`` map windows is described with the
current model every epoch; each query's positive is its nearest map window within
``pos_frames`` frames, its negatives the ``negatives_per_triplet`` nearest beyond
``neg_frames``; the ``keep_hardest`` queries with the largest triplet loss are trained on, in
batches of ``batch_triplets``, with a margin triplet loss on L2 distances of unit descriptors.

Map frame i and query frame i of the two training traverses show the same place.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from tqdm import tqdm

from vdna_pr_ros.backbones.base import Backbone
from vdna_pr_ros.baselines.vlad import (
    CLUSTERS, fit_centres, local_sets, NetVlad, resolve_vlad_layer, sample_local,
    save_seqvlad_checkpoint)
from vdna_pr_ros.config import Config, TrainConfig
from vdna_pr_ros.errors import DatasetError, TrainingError
from vdna_pr_ros.io.sources import open_source

LOG = logging.getLogger(__name__)
#: Windows described at once while mining (bounds memory to chunk x L x P x C floats).
DESCRIBE_CHUNK = 32


def extract_local(backbone: Backbone, frames: Iterable, layer: str,
                  batch_size: int = 8) -> np.ndarray:
    """(F, C, P) float16 local features of one layer for ordered frames (``.rgb``)."""
    index = backbone.layer_names.index(layer)
    parts, batch = [], []
    for frame in frames:
        batch.append(frame.rgb)
        if len(batch) == batch_size:
            parts.append(backbone.forward(batch)[index].half().numpy())
            batch = []
    if batch:
        parts.append(backbone.forward(batch)[index].half().numpy())
    if not parts:
        raise DatasetError('the training source yielded no frames')
    return np.concatenate(parts)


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


def mine(model: NetVlad, map_local: np.ndarray, query_local: np.ndarray, seq_len: int,
         cfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """(keep, 2 + n_neg) rows of [query start, positive start, negative starts...]."""
    n_win = min(len(map_local), len(query_local)) - seq_len + 1
    queries = np.sort(rng.choice(n_win, min(cfg.cache_queries, n_win), replace=False))
    pool = np.sort(rng.choice(n_win, min(cfg.cache_negatives, n_win), replace=False))
    q_desc = describe(model, query_local, queries, seq_len).float()
    m_desc = describe(model, map_local, pool, seq_len).float()
    dist = (2 - 2 * q_desc @ m_desc.T).clamp_min(0).sqrt()  # unit descriptors
    gap = np.abs(queries[:, None] - pool[None, :])
    pos_d = torch.where(torch.from_numpy(gap <= cfg.pos_frames), dist, torch.inf)
    neg_d = torch.where(torch.from_numpy(gap > cfg.neg_frames), dist, torch.inf)
    n_neg = cfg.negatives_per_triplet
    best_pos, pos_i = pos_d.min(dim=1)
    neg_v, neg_i = torch.topk(neg_d, n_neg, dim=1, largest=False)
    loss = (cfg.margin + best_pos[:, None] - neg_v).clamp_min(0).sum(dim=1)
    valid = torch.isfinite(best_pos) & torch.isfinite(neg_v).all(dim=1)
    loss = torch.where(valid, loss, -1.0)
    keep = torch.argsort(loss, descending=True)[:cfg.keep_hardest]
    keep = keep[loss[keep] > 0]
    rows = np.concatenate([queries[keep.numpy(), None], pool[pos_i[keep].numpy(), None],
                           pool[neg_i[keep].numpy()]], axis=1)
    return rows


def triplet_loss(model: NetVlad, map_local: np.ndarray, query_local: np.ndarray,
                 rows: np.ndarray, seq_len: int, margin: float) -> torch.Tensor:
    """Mean margin triplet loss of a batch of mined rows."""
    anchor = describe(model, query_local, rows[:, 0], seq_len, grad=True)
    others = describe(model, map_local, rows[:, 1:].ravel(), seq_len, grad=True)
    others = others.view(rows.shape[0], rows.shape[1] - 1, -1)
    d = (anchor[:, None] - others).norm(dim=-1)
    return (margin + d[:, :1] - d[:, 1:]).clamp_min(0).mean()


def train_seqvlad(map_local: np.ndarray, query_local: np.ndarray, seq_len: int,
                  cfg: TrainConfig, clusters: int = CLUSTERS,
                  progress: bool = True) -> tuple[NetVlad, dict]:
    """Initialise NetVLAD from k-means on the map, then train it; return (model, history)."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    centres = fit_centres(map_local, clusters, seed=cfg.seed + 1)
    model = NetVlad(clusters, map_local.shape[1])
    alpha = model.init_from(centres, torch.from_numpy(sample_local(map_local, 20000)))
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    history = {'alpha': alpha, 'epochs': []}
    for epoch in range(cfg.epochs):
        rows = mine(model.eval(), map_local, query_local, seq_len, cfg, rng)
        if rows.shape[0] == 0:
            LOG.info('epoch %d: no violating triplet left; stopping', epoch)
            break
        model.train()
        losses = []
        order = rng.permutation(rows.shape[0])
        batches = range(0, order.size, cfg.batch_triplets)
        for i in tqdm(batches, desc=f'seqvlad epoch {epoch + 1}', disable=not progress,
                      leave=False):
            loss = triplet_loss(model, map_local, query_local,
                                rows[order[i:i + cfg.batch_triplets]], seq_len, cfg.margin)
            if not torch.isfinite(loss):
                raise TrainingError(f'seqvlad-frozen: loss became {loss.item()!r} in epoch '
                                    f'{epoch + 1}; lower train.lr (now {cfg.lr!r})')
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        history['epochs'].append({'mined': int(rows.shape[0]),
                                  'loss': float(np.mean(losses))})
        LOG.info('seqvlad epoch %d: %d hard triplets, mean loss %.4f', epoch + 1,
                 rows.shape[0], np.mean(losses))
    return model.eval(), history


def _frames(path: str, start: int, stop: int):
    for frame in open_source(path):
        if stop and frame.index >= stop:
            return
        if frame.index >= start:
            yield frame


def train_from_sources(backbone: Backbone, train, selection: str, config: Config,
                       out_path: str | Path) -> Path:
    """Extract a training route's local features, train, and save the checkpoint."""
    layer = resolve_vlad_layer(selection, list(backbone.layer_names))
    batch = config.backbone.batch_size
    map_local = extract_local(backbone, _frames(train.map, train.start, train.stop), layer,
                              batch)
    query_local = extract_local(backbone, _frames(train.query, train.start, train.stop),
                                layer, batch)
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
