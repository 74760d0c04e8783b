"""
The node's fast path for ``vdna-quantile``: same descriptors, a fraction of the work per frame.

:class:`IncrementalDescriber` has :class:`~vdna_pr_ros.pipeline.streaming.StreamingDescriber`'s
interface (``encode`` / ``push_encoded`` / ``push`` / ``reset``, the ``window`` bookkeeping of
stamps, gaps and resets) but keeps each frame sparse (per neuron a hot-bin count plus the bin
of every other activation) with incremental window sums (:mod:`vdna_pr_ros.vdna.incremental`)
instead of dense per-frame counts, so the window moves ~0.27 M activations per MobileNetV2
frame instead of ~5 M counts three times. The codes are bit-identical to the reference
path's; :func:`make_describer` picks this path where it applies (``node.incremental_window``)
and the reference otherwise.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.methods import Method, QuantileVdna
from vdna_pr_ros.pipeline.streaming import check_descriptor, StageTimer, StreamingDescriber
from vdna_pr_ros.vdna.incremental import (available, FrameBins, IncrementalQuantiles,
                                          IndexBinner)

LOG = logging.getLogger(__name__)


def incremental_applies(encoder: FrameEncoder, method: Method) -> bool:
    """Whether :class:`IncrementalDescriber` computes ``method`` (quantile codes of counts)."""
    return (type(method) is QuantileVdna and encoder.needs == {'counts'}
            and encoder.calibration is not None and available(encoder.calibration))


def make_describer(encoder: FrameEncoder, method: Method, seq_len: int, max_gap_ns: int = 0,
                   incremental: bool = True) -> StreamingDescriber:
    """Return the incremental describer where it applies and is wanted, else the reference."""
    if incremental and incremental_applies(encoder, method):
        return IncrementalDescriber(encoder, method, seq_len, max_gap_ns)
    if incremental:
        LOG.info('node.incremental_window: %s has no incremental path; using the reference '
                 'window', method.name)
    return StreamingDescriber(encoder, method, seq_len, max_gap_ns)


class IncrementalDescriber(StreamingDescriber):
    """RGB frames in, ``vdna-quantile`` descriptors of full windows out (incremental window)."""

    def __init__(self, encoder: FrameEncoder, method: QuantileVdna, seq_len: int,
                 max_gap_ns: int = 0) -> None:
        """Bin with ``encoder``'s backbone and calibration; describe with ``method``."""
        super().__init__(encoder, method, seq_len, max_gap_ns)  # window: stamps, gaps, resets
        self.binner = IndexBinner(encoder.calibration)
        self.state = IncrementalQuantiles(encoder.calibration, seq_len, method.cfg.quantiles)

    def encode(self, rgb: np.ndarray, timer: StageTimer | None = None,
               layers_out: list | None = None) -> FrameBins:
        """Backbone and bin indices of one frame (NaN/inf raise ActivationError)."""
        timer = timer or StageTimer()
        layers = self.encoder.backbone.forward([rgb])
        if layers_out is not None:
            layers_out.extend(layers)
        timer.lap('backbone')
        frame = self.binner.bin_frame(layers)
        timer.lap('binning')
        return frame

    def push_encoded(self, frame: FrameBins, stamp_ns: int, timer: StageTimer | None = None,
                     ) -> tuple[torch.Tensor | None, str | None]:
        """Add one encoded frame; return ``(descriptor (D,) or None until full, reset reason)``."""
        timer = timer or StageTimer()
        reason = self.window.push(None, None, stamp_ns)
        if reason is not None:
            self.state.reset()  # the window emptied itself before this frame
        self.state.push(frame)
        timer.lap('window')
        if not self.state.full:
            return None, reason
        desc = self.method.from_codes(self.state.codes()[None])[0]
        timer.lap('descriptor')
        return check_descriptor(desc, self.method.name), reason

    def reset(self) -> None:
        """Empty the window (the next L frames start a new sequence)."""
        super().reset()
        self.state.reset()
