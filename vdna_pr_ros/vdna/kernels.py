"""
Compiled binning kernel: one fused pass computes each activation's bin and counts it.

The torch path in :mod:`.histogram` makes several full passes (subtract, scale, convert,
offset, scatter) over every activation; for a fast backbone such as MobileNetV2 those passes
cost more than the forward itself. Numba fuses them into one pass over memory with the same
float32 arithmetic as ``torch.histc``, so counts stay identical. The loop is compiled machine
code, not a Python loop. Without numba the torch path is used.
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a pinned dependency
    numba = None


def _bin_layer(x, lo, width, bins, out, start):  # pragma: no cover - compiled
    nbins = np.float32(bins)
    last = bins - 1
    bad = 0
    for b in range(x.shape[0]):
        for c in range(x.shape[1]):
            left = lo[c]
            span = width[c]
            row = start + c
            for p in range(x.shape[2]):
                value = x[b, c, p]
                if not np.isfinite(value):
                    bad += 1
                    continue
                pos = (value - left) * nbins / span
                i = int(pos) if pos > 0 else 0
                if i > last:
                    i = last
                out[b, row, i] += 1
    return bad


if numba is not None:
    bin_layer = numba.njit(cache=True, nogil=True, fastmath=False)(_bin_layer)
else:
    bin_layer = None


def bin_layers_compiled(layers, lo: np.ndarray, width: np.ndarray, bins: int,
                        dtype: np.dtype) -> tuple[np.ndarray, int]:
    """
    Count per-layer float32 activations into (batch, neurons, bins) bins; count non-finite ones.

    Non-finite values are skipped and counted in the same pass, so checking for NaN/inf costs
    no extra pass over the activations.
    """
    batch = layers[0].shape[0]
    out = np.zeros((batch, lo.shape[0], bins), dtype=dtype)
    start = bad = 0
    for act in layers:
        stop = start + act.shape[1]
        bad += bin_layer(np.ascontiguousarray(act, dtype=np.float32), lo[start:stop],
                         width[start:stop], bins, out, start)
        start = stop
    return out, bad


def _replace_frame(total, old, new, evict):  # pragma: no cover - compiled
    for i in range(total.shape[0]):
        value = new[i]
        if evict:
            total[i] += value - old[i]
        else:
            total[i] += value
        old[i] = value


if numba is not None:
    replace_frame = numba.njit(cache=True, nogil=True)(_replace_frame)
else:
    replace_frame = None


def _scan_levels(row, first, stop, below, j, k, total, bins, out):  # pragma: no cover
    """
    Place quantile levels j, j+1, ... that fall in bins first..stop-1 of one count row.

    ``below`` is the count before bin ``first``; returns the count after bin ``stop - 1`` and
    the next level to place. Shared by both quantile kernels, so their codes are identical.
    """
    target = (j + 0.5) / k * total
    for b in range(first, stop):
        mass = float(row[b])
        cum = below + mass
        while j < k and cum >= target:
            frac = (target - below) / mass if mass > 0 else 0.0
            frac = min(max(frac, 0.0), 1.0)
            out[j] = (b + frac) / bins * 2.0 - 1.0
            j += 1
            target = (j + 0.5) / k * total
        below = cum
    return below, j


if numba is not None:
    _scan_levels = numba.njit(cache=True, nogil=True)(_scan_levels)


def _quantiles(counts, k, out):  # pragma: no cover - compiled
    rows, bins = counts.shape
    for r in range(rows):
        total = 0.0
        for b in range(bins):
            total += counts[r, b]
        if total <= 0:
            for j in range(k):
                out[r, j] = 0.0
            continue
        _, j = _scan_levels(counts[r], 0, bins, 0.0, 0, k, total, bins, out[r])
        while j < k:  # rounding left the last level above the total
            out[r, j] = 1.0
            j += 1


if numba is not None:
    quantiles_from_counts = numba.njit(cache=True, nogil=True)(_quantiles)
else:
    quantiles_from_counts = None


# -- incremental window (the node's fast path, see vdna/incremental.py) ---------------------
def _bin_sparse(x, lo, width, bins, hot, row0, pos, out, offsets, hot_count):  # pragma: no cover
    """
    Bin one frame's (C, P) layer like _bin_layer, keeping each neuron's hot bin as a count.

    Row ``row0 + c``'s other bin indices go to ``out[offsets[row] : offsets[row + 1]]`` from
    ``pos`` on; returns ``(non-finite values, next free position)``. The first loop over a
    row has no branch (it vectorises); the second writes every index and advances only off
    the hot bin, so the ~2/3 of MobileNetV2 activations that are the ReLU's 0 cost no
    mispredicted branch.
    """
    nbins = np.float32(bins)
    last = bins - 1
    bad = 0
    row_bins = np.empty(x.shape[1], np.int32)
    for c in range(x.shape[0]):
        left = lo[c]
        span = width[c]
        for p in range(x.shape[1]):
            value = x[c, p]
            bad += 0 if np.isfinite(value) else 1
            v = (value - left) * nbins / span
            i = int(v) if v > 0 else 0  # NaN lands in 0; a non-finite frame raises anyway
            row_bins[p] = min(max(i, 0), last)
        h = hot[c]
        offsets[row0 + c] = pos
        n_hot = 0
        for p in range(x.shape[1]):
            i = row_bins[p]
            out[pos] = i
            is_hot = i == h
            pos += 1 - is_hot
            n_hot += is_hot
        hot_count[row0 + c] = n_hot
    offsets[row0 + x.shape[0]] = pos
    return bad, pos


def _move_sparse(sums, blocks, shift, hot, new, new_off, new_hot, old, old_off, old_hot,
                 evict):  # pragma: no cover - compiled
    """
    Count a frame into the window sums (and their block sums), uncount the evicted one.

    Each neuron's hot bin moves by one addition of the two frames' hot counts; only the other
    activations (~1/3 for MobileNetV2) are counted one by one, so the long runs of increments
    of one counter, each waiting on the one before, are gone. (Placing the quantile levels
    in the same pass, while the row is in cache, measured no faster.)
    """
    for r in range(sums.shape[0]):
        h = hot[r]
        delta = new_hot[r] - old_hot[r] if evict else new_hot[r]
        sums[r, h] += delta
        blocks[r, h >> shift] += delta
        for p in range(new_off[r], new_off[r + 1]):
            b = new[p]
            sums[r, b] += 1
            blocks[r, b >> shift] += 1
        if evict:
            for p in range(old_off[r], old_off[r + 1]):
                b = old[p]
                sums[r, b] -= 1
                blocks[r, b >> shift] -= 1


def _row_levels(row, block_row, shift, k, out):  # pragma: no cover - compiled
    """
    _quantiles of one row of counts, visiting only the blocks where a level falls.

    Block sums locate the bin of each level in ~blocks + k x block-size steps instead of two
    passes over every bin; inside a block _scan_levels places the levels as it does for
    _quantiles, on the same integer cumulative counts, so the codes are bit-identical.
    """
    bins = row.shape[0]
    n_blocks = block_row.shape[0]
    size = 1 << shift
    total = 0.0
    for q in range(n_blocks):
        total += block_row[q]
    if total <= 0:
        for j in range(k):
            out[j] = 0.0
        return
    j = 0
    target = (j + 0.5) / k * total
    start = 0.0
    q = 0
    while j < k and q < n_blocks:
        end = start + block_row[q]
        if end >= target:  # a level falls in this block: scan its bins
            _, j = _scan_levels(row, q * size, min((q + 1) * size, bins), start, j, k, total,
                                bins, out)
            target = (j + 0.5) / k * total
        start = end
        q += 1
    while j < k:
        out[j] = 1.0
        j += 1


def _block_quantiles(sums, blocks, shift, k, out):  # pragma: no cover - compiled
    """_row_levels of every row of ``sums``."""
    for r in range(sums.shape[0]):
        _row_levels(sums[r], blocks[r], shift, k, out[r])


if numba is not None:
    _row_levels = numba.njit(cache=True, nogil=True)(_row_levels)
    bin_sparse = numba.njit(cache=True, nogil=True)(_bin_sparse)
    move_sparse = numba.njit(cache=True, nogil=True)(_move_sparse)
    block_quantiles = numba.njit(cache=True, nogil=True)(_block_quantiles)
else:
    bin_sparse = move_sparse = block_quantiles = None
