"""
Descriptor matching: nearest neighbours with Lowe's ratio test and an optional cross-check.

Binary (ORB) descriptors are compared by a compiled Hamming kernel that makes one pass over
the query x candidate pairs (a row of distances at a time) and keeps, per query descriptor,
the best and second-best distance and, per candidate descriptor, its best query (for the
cross-check): OpenCV's brute-force matcher was several times slower in this OpenCV build.
SIFT uses one matrix product.
"""

from __future__ import annotations

from llvmlite import ir
import numba
from numba import types
from numba.extending import intrinsic
import numpy as np


@intrinsic
def _popcount(typingctx, value):  # noqa: D401 (a numba intrinsic, not a function)
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):
        fn = builder.module.declare_intrinsic('llvm.ctpop', [ir.IntType(64)])
        return builder.call(fn, args)
    return sig, codegen


@numba.njit(nogil=True, cache=True)
def _hamming_best(query, cand_t):  # pragma: no cover - compiled
    # One query row at a time into a buffer, with branch-free inner loops the compiler turns
    # into vector popcounts (2.3x the per-pair branching loop on this machine); the second
    # best is the best again when it is tied, else the least distance above it.
    n, words, m = query.shape[0], cand_t.shape[0], cand_t.shape[1]
    big = np.int32(1 << 30)
    best = np.empty(n, np.int32)
    second = np.empty(n, np.int32)
    best_j = np.empty(n, np.int64)
    col_best = np.full(m, big, np.int32)
    col_i = np.full(m, -1, np.int64)
    row = np.empty(m, np.int32)
    for i in range(n):
        b = big
        if words == 4:  # ORB: 32 bytes
            q0, q1, q2, q3 = query[i, 0], query[i, 1], query[i, 2], query[i, 3]
            for j in range(m):
                d = np.int32(_popcount(q0 ^ cand_t[0, j]) + _popcount(q1 ^ cand_t[1, j])
                             + _popcount(q2 ^ cand_t[2, j]) + _popcount(q3 ^ cand_t[3, j]))
                row[j] = d
                b = min(b, d)
        else:
            row[:] = 0
            for w in range(words):
                qw = query[i, w]
                for j in range(m):
                    row[j] += np.int32(_popcount(qw ^ cand_t[w, j]))
            for j in range(m):
                b = min(b, row[j])
        ties = 0
        s = big
        for j in range(m):
            d = row[j]
            ties += d == b
            s = min(s, d if d > b else big)
            better = d < col_best[j]
            col_best[j] = d if better else col_best[j]
            col_i[j] = i if better else col_i[j]
        bj = 0
        while row[bj] != b:
            bj += 1
        best[i], best_j[i] = b, bj
        second[i] = b if ties > 1 else s
    return best_j, best, second, col_i


def _as_words(desc: np.ndarray) -> np.ndarray:
    """View (n, bytes) uint8 as (n, words) uint64, padding bytes to a multiple of 8."""
    pad = (-desc.shape[1]) % 8
    if pad:
        desc = np.pad(desc, ((0, 0), (0, pad)))
    return np.ascontiguousarray(desc).view(np.uint64)


def _l2_best(query: np.ndarray, cand: np.ndarray):
    q, c = query.astype(np.float32), cand.astype(np.float32)
    d2 = (q * q).sum(1)[:, None] + (c * c).sum(1)[None, :] - 2.0 * q @ c.T
    d = np.sqrt(np.maximum(d2, 0.0))
    if d.shape[1] >= 2:
        two = np.argpartition(d, 1, axis=1)[:, :2]
    else:
        two = np.zeros((d.shape[0], 2), np.int64)
    rows = np.arange(d.shape[0])
    pair = d[rows[:, None], two]
    first = np.argmin(pair, axis=1)
    best_j = two[rows, first]
    second = pair[rows, 1 - first] if d.shape[1] >= 2 else np.full(d.shape[0], np.inf)
    return best_j, d[rows, best_j], second, np.argmin(d, axis=0)


def match(query: np.ndarray, cand: np.ndarray, norm: str = 'hamming', ratio: float = 0.8,
          mutual: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Return index arrays ``(qi, ci)`` of the accepted matches between two descriptor sets."""
    if len(query) == 0 or len(cand) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty
    if norm == 'hamming':
        cand_t = np.ascontiguousarray(_as_words(cand).T)
        best_j, best, second, col_i = _hamming_best(_as_words(query), cand_t)
    else:
        best_j, best, second, col_i = _l2_best(query, cand)
    # Without a second neighbour the ratio test cannot reject: only the cross-check applies.
    keep = best.astype(np.float64) < ratio * second.astype(np.float64)
    if len(cand) < 2:
        keep[:] = True
    qi = np.flatnonzero(keep)
    ci = np.asarray(best_j)[qi]
    if mutual:
        ok = np.asarray(col_i)[ci] == qi
        qi, ci = qi[ok], ci[ok]
    return qi.astype(np.int64), ci.astype(np.int64)
