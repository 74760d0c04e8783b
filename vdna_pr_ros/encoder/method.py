"""
The trained-encoder methods ``vdna-pr`` (E's codes) and ``vdna-pr-w`` (W's output).

``vdna-pr`` encodes each selected neuron's window histogram with E and concatenates the unit
codes (VDNA-PR_all, _12, _9:12, ... by ``descriptor.selection``), compared with L2; W is dropped
as in the paper. ``vdna-pr-w`` keeps W and returns its d-dimensional output over all neurons.
Both load ``descriptor.checkpoint`` and refuse features of another backbone or calibration.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
import logging
from pathlib import Path

import torch

from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint
from vdna_pr_ros.encoder.model import code_descriptor
from vdna_pr_ros.encoder.shipped import load_shipped, SHIPPED_NAME
from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.features.windows import WindowBatch
from vdna_pr_ros.methods import Method, QuantileVdna
from vdna_pr_ros.vdna.histogram import normalise

LOG = logging.getLogger(__name__)


@lru_cache(maxsize=4)
def _load(path: str, mtime_ns: int) -> EncoderCheckpoint:
    return EncoderCheckpoint.load(path)


def load_checkpoint(path: str) -> EncoderCheckpoint:
    """Load a checkpoint once per file version; '' is the shipped encoder."""
    if not path:
        shipped = load_shipped()
        if shipped is None:
            raise ConfigError('no descriptor.checkpoint given and the shipped encoder is not '
                              'installed; pass an encoder checkpoint from vdna-pr-train or use '
                              '--method vdna-quantile')
        return shipped
    p = Path(path)
    mtime = p.stat().st_mtime_ns if p.exists() else 0
    return _load(str(p), mtime)


def pool_bins(counts: torch.Tensor, pool: int) -> torch.Tensor:
    """
    Sum each run of ``pool`` neighbouring bins of (..., bins) counts.

    Bins are uniform over the same ranges, so this is exactly the histogram E was trained on.
    ``pool`` strided adds: a sum over a trailing axis of 5 runs several times slower on a CPU.
    """
    out = counts[..., 0::pool].clone()
    for k in range(1, pool):
        out += counts[..., k::pool]
    return out


class VdnaPr(Method):
    """E's unit codes of the selected neurons, concatenated (VDNA-PR_<selection>)."""

    name = 'vdna-pr'

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict) -> None:
        self.checkpoint = load_checkpoint(cfg.checkpoint)
        self.checkpoint.check_compatible(calibration_meta)
        super().__init__(cfg, calibration_meta)
        self.encoder = self.checkpoint.encoder
        self.pool = self.checkpoint.pooling(int(calibration_meta['bins']))
        #: Window length E was trained with (a map may use another; recorded, not enforced).
        self.trained_seq_len = self.checkpoint.seq_len

    def describe(self) -> dict:
        """Compatibility keys, plus the encoder's identity."""
        return {**super().describe(), 'checkpoint': str(self.cfg.checkpoint),
                'encoder_id': self.checkpoint.encoder_id,
                'code_dim': self.checkpoint.encoder.code_dim}

    def size_label(self, seq_len: int) -> str:
        """N_sel x h."""
        return f'{self.neurons.numel()} x {self.checkpoint.encoder.code_dim}'

    def codes(self, batch: WindowBatch) -> torch.Tensor:
        """(W, N_sel, h) unit codes of the selected neurons."""
        counts = batch.counts[:, self.neurons]
        if self.pool > 1:
            counts = pool_bins(counts, self.pool)
        return self.encoder.encode(normalise(counts))

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, N_sel * h) unit-norm descriptors."""
        return code_descriptor(self.codes(batch))

    @classmethod
    def create(cls, cfg: DescriptorConfig, calibration_meta: dict) -> Method:
        """Build ``vdna-pr``; without a checkpoint the shipped E, or its quantile fallback."""
        if cls is not VdnaPr:
            return cls(cfg, calibration_meta)
        return build_vdna_pr(cfg, calibration_meta)


class VdnaPrW(VdnaPr):
    """W's d-dimensional output over all neurons (VDNA-PR_W)."""

    name = 'vdna-pr-w'

    def __init__(self, cfg: DescriptorConfig, calibration_meta: dict) -> None:
        if cfg.selection not in ('', 'all'):
            raise ConfigError(f'method vdna-pr-w projects all neurons with W; selection '
                              f'{cfg.selection!r} is not possible (use selection all, or '
                              'method vdna-pr for a neuron subset)')
        super().__init__(cfg, calibration_meta)
        if self.checkpoint.head is None:
            raise ConfigError(f'checkpoint {cfg.checkpoint!r} holds no head W; use method '
                              'vdna-pr')
        self.head = self.checkpoint.head

    def size_label(self, seq_len: int) -> None:
        """W's output length."""
        return None

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, d) unit-norm outputs of W."""
        with torch.no_grad():
            return self.head(self.codes(batch))


def build_vdna_pr(cfg: DescriptorConfig, calibration_meta: dict) -> Method:
    """
    ``vdna-pr``; with no checkpoint, the shipped E, or ``vdna-quantile`` when it does not fit.

    The shipped E was trained on one backbone's layers: features of another backbone (or
    layer list) fall back to the training-free code, saying why in one log line. A checkpoint
    named explicitly must fit; a mismatch is an error.
    """
    if cfg.checkpoint:
        return VdnaPr(cfg, calibration_meta)
    shipped = load_shipped()
    reason = 'it is not installed'
    if shipped is not None:
        try:
            shipped.check_compatible(calibration_meta)
            return VdnaPr(cfg, calibration_meta)
        except IncompatibleArtefactError as err:
            reason = str(err).split('. ')[0]
    fallback = dataclasses.replace(cfg, method=QuantileVdna.name)
    LOG.warning('vdna-pr: the shipped encoder %s does not fit these features (%s); using '
                'vdna-quantile', SHIPPED_NAME, reason)
    return QuantileVdna(fallback, calibration_meta)
