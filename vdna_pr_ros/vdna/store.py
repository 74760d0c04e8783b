"""
Save/load window VDNAs compactly: summed integer counts plus their calibration metadata.

Counts are stored, not normalised floats: a window's counts are small integers (at most L x
positions), and normalising on load (:func:`vdna_pr_ros.vdna.histogram.normalise`) is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from vdna_pr_ros.artefacts import load_artefact, require_match, save_artefact
from vdna_pr_ros.vdna.calibration import Calibration
from vdna_pr_ros.vdna.histogram import normalise

VDNA_KIND = 'vdna'
VDNA_VERSION = 1


@dataclass
class VdnaSet:
    """Window VDNAs of one traverse: (windows, neurons, bins) counts + metadata."""

    counts: torch.Tensor
    seq_len: int
    calibration_meta: dict
    names: list[str]

    def histograms(self) -> torch.Tensor:
        """Normalised float32 histograms; each neuron sums to 1."""
        return normalise(self.counts)

    def check_calibration(self, calibration: Calibration) -> None:
        """Fail when these VDNAs were binned under another calibration."""
        require_match('VDNA calibration', calibration.calibration_id,
                      self.calibration_meta.get('calibration_id'),
                      'VDNAs are only comparable under one calibration')

    def save(self, path) -> None:
        """Write atomically; counts narrowed to int16 when they fit."""
        counts = self.counts
        if int(counts.max()) < 32768:
            counts = counts.to(torch.int16)
        meta = {'seq_len': self.seq_len, 'calibration': self.calibration_meta,
                'names': self.names}
        save_artefact(path, VDNA_KIND, VDNA_VERSION, meta, {'counts': counts})

    @classmethod
    def load(cls, path) -> 'VdnaSet':
        """Read a file written by :meth:`save`."""
        meta, tensors = load_artefact(path, VDNA_KIND, VDNA_VERSION)
        return cls(tensors['counts'].to(torch.int32), int(meta['seq_len']), meta['calibration'],
                   list(meta['names']))
