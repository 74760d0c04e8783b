"""
Dense geometric verification on the backbone's own activation maps (training-free, no ROS).

Local features fail where VDNA-PR is meant to work: ORB and SIFT find few repeatable corners
at night and none in a 64x32 frame, yet the backbone that describes every frame has already
computed a grid of local descriptors for it. This module verifies a candidate pair on those
grids, with no extra network pass:

1. :func:`dense_features`: each cell of one intermediate layer's map (C x H x W, e.g.
   MobileNetV2 ``expanded_conv_12/expand``, 576 x 14 x 14) becomes a descriptor, its C
   channels L2-normalised (after removing the image's mean cell, optional, so that what all
   cells share, the scene's overall look, does not make every cell match every cell); cell
   centres are kept in pixels of the original image (the backbone resizes the whole frame to
   its square input, so x and y scale separately). Cells whose activations are all zero carry
   no descriptor and are dropped.
2. Mutual nearest neighbours on cosine similarity with Lowe's ratio test on the descriptor
   distances ``sqrt(2 - 2 cos)``.
3. Optional coarse-to-fine refinement on a finer layer of the same backbone (e.g.
   ``expanded_conv_6/expand``, 28 x 28): each query sub-cell of a coarse match takes its best
   fine cell in a window around the matched candidate cell, so the point positions that the
   model sees are quantised at the finer grid and the tentative matches multiply.
4. RANSAC (``cv2.USAC_MAGSAC``) on the matched points in original-image pixels: a fundamental
   matrix or a homography (configurable). Inliers are counted with a threshold in pixels of
   the original image: ``ransac_px`` when set, otherwise ``ransac_cells`` times the side of
   the (finest) grid cell in that image, because the grid quantisation, not the image
   resolution, bounds how well two cell centres can agree.
5. A spatial-spread check: the inliers must occupy at least ``min_spread`` of a
   ``spread_grid`` x ``spread_grid`` partition of both images, so a few matches clustered on
   one self-similar patch (a door, a stretch of wall) do not verify.

The outcome is the same :class:`~vdna_pr_ros.verification.geometry.PairResult` the ORB path
returns; :func:`dense_evidence` gives the full evidence (spread, threshold in pixels, points).

Defaults (:class:`DenseParams`, from ``VerifyConfig``), chosen on Corridor and the Nordland
training part, never on Gardens Point: ``min_inliers`` 83 is just above the 99.5th percentile
of 800 Nordland winter-vs-summer pairs at least 2 minutes apart (4 of them reach up to 175 and
were not inspected); Corridor's far pairs reach 183 inliers (fundamental) and 139
(homography), so a map should store its own threshold (:func:`calibrate_min_inliers`). A
ratio-test radius of 2 cells separated true from far pairs better than 1 on both; the
fundamental matrix put more true pairs above the far ones on Nordland (about 8 in 10 against
5 to 6), Corridor prefers a homography.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
import threading
import time

import cv2
import numpy as np

from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.verification.geometry import NOT_VERIFIABLE, PairResult, REJECTED, VERIFIED

#: RANSAC models and the fewest matches each is fitted to.
DENSE_MODELS = {'fundamental': 8, 'homography': 4}
#: Grids smaller than this on either side are not verifiable (no geometry in 2 x 2 cells).
MIN_GRID_SIDE = 4


@dataclass(frozen=True)
class DenseFeatures:
    """The grid descriptors of one frame's activation map, positions in original pixels."""

    #: (n, C) float32 unit descriptors of the n cells kept (all-zero cells are dropped).
    descriptors: np.ndarray
    #: (n, 2) float32 cell centres (x, y) in pixels of the original image.
    points: np.ndarray
    #: (n,) int64 flat index ``row * grid_w + col`` of each kept cell in the coarse grid.
    cells: np.ndarray
    #: Coarse grid (height, width) in cells.
    grid: tuple[int, int]
    #: Original image (width, height) in pixels.
    size: tuple[int, int]
    #: Finer layer for refinement: (h2, w2, C2) float32 unit vectors (zero where a cell is
    #: all-zero), or None.
    fine: np.ndarray | None = None

    @classmethod
    def from_cells(cls, descriptors: np.ndarray, cells: np.ndarray, grid: tuple[int, int],
                   size: tuple[int, int]) -> 'DenseFeatures':
        """Rebuild stored features: unit rows of the kept ``cells`` of a ``grid``."""
        rows, cols = np.divmod(np.asarray(cells, np.int64), int(grid[1]))
        points = np.stack([(cols + 0.5) * (size[0] / grid[1]),
                           (rows + 0.5) * (size[1] / grid[0])], axis=1).astype(np.float32)
        return cls(np.asarray(descriptors, np.float32), points.reshape(-1, 2),
                   np.asarray(cells, np.int64), (int(grid[0]), int(grid[1])),
                   (int(size[0]), int(size[1])))

    def __len__(self) -> int:
        """Return the number of coarse cells with a descriptor."""
        return int(self.descriptors.shape[0])

    def cell_size(self, fine: bool = False) -> tuple[float, float]:
        """Return the (width, height) of one coarse (or fine) grid cell in original pixels."""
        h, w = self.fine.shape[:2] if fine and self.fine is not None else self.grid
        return self.size[0] / w, self.size[1] / h


_DEFAULTS = VerifyConfig()


@dataclass(frozen=True)
class DenseParams:
    """
    Settings of dense verification: the ``verify.dense_*`` config fields, their defaults.

    Each field's meaning and how its default was chosen is documented once, on the config
    field of the same name (``verify.dense_<name>``; ``mutual`` and ``ransac_iters`` are the
    local-feature path's fields, shared).
    """

    ratio: float = _DEFAULTS.dense_ratio
    mutual: bool = _DEFAULTS.mutual
    ratio_radius: int = _DEFAULTS.dense_ratio_radius
    refine: bool = _DEFAULTS.dense_refine
    model: str = _DEFAULTS.dense_model
    ransac_px: float = _DEFAULTS.dense_ransac_px
    ransac_cells: float = _DEFAULTS.dense_ransac_cells
    ransac_iters: int = _DEFAULTS.ransac_iters
    #: RANSAC confidence (not a config field).
    confidence: float = 0.999
    min_inliers: int = _DEFAULTS.dense_min_inliers
    min_spread: float = _DEFAULTS.dense_min_spread
    spread_grid: int = _DEFAULTS.dense_spread_grid
    min_inliers_coarse: int = _DEFAULTS.dense_min_inliers_coarse

    def __post_init__(self) -> None:
        """Reject settings that cannot work, naming the field."""
        if self.model not in DENSE_MODELS:
            raise ConfigError(f'verify.dense_model {self.model!r} is not one of '
                              f'{sorted(DENSE_MODELS)}')
        if not 0.0 < self.ratio <= 1.0:
            raise ConfigError(f'verify.dense_ratio {self.ratio} must be in (0, 1]')
        if self.ransac_px < 0 or self.ransac_cells <= 0:
            raise ConfigError(f'verify.dense_ransac_px {self.ransac_px} must be >= 0 and '
                              f'verify.dense_ransac_cells {self.ransac_cells} > 0')
        if (min(self.min_inliers, self.min_inliers_coarse) < 1 or self.spread_grid < 1
                or not 0 <= self.min_spread <= 1):
            raise ConfigError(f'dense verification: min_inliers {self.min_inliers} and '
                              f'spread_grid {self.spread_grid} must be >= 1, min_spread '
                              f'{self.min_spread} in [0, 1]')

    @classmethod
    def from_config(cls, cfg) -> 'DenseParams':
        """Build from a :class:`~vdna_pr_ros.config.VerifyConfig`'s ``dense_*`` fields."""
        return cls(cfg.dense_ratio, cfg.mutual, cfg.dense_ratio_radius, cfg.dense_refine,
                   cfg.dense_model, cfg.dense_ransac_px, cfg.dense_ransac_cells,
                   cfg.ransac_iters, cls.confidence, cfg.dense_min_inliers,
                   cfg.dense_min_spread, cfg.dense_spread_grid, cfg.dense_min_inliers_coarse)

    def needed_inliers(self, refined: bool) -> int:
        """Return the inliers a pair needs, refined on a finer layer or on the coarse grid."""
        return self.min_inliers if refined else self.min_inliers_coarse


@dataclass(frozen=True)
class DenseEvidence:
    """Everything one dense verification measured (the PairResult is its summary)."""

    status: str
    #: Tentative matches given to RANSAC (after refinement when it ran).
    matches: int = 0
    #: Coarse mutual ratio-test matches.
    coarse_matches: int = 0
    inliers: int = 0
    #: Fraction of the spread grid occupied by the inliers, the smaller of the two images.
    spread: float = 0.0
    #: Inlier threshold used, in pixels of the query's original image.
    threshold_px: float = 0.0
    model: str = ''
    refined: bool = False
    #: Inlier points (k, 2) in the query's and the candidate's original pixels.
    query_points: np.ndarray | None = None
    cand_points: np.ndarray | None = None
    time_ms: float = 0.0

    def result(self) -> PairResult:
        """Return the :class:`PairResult` the ORB path would give for this outcome."""
        return PairResult(self.status, self.matches, self.inliers, model=self.model,
                          time_ms=self.time_ms)


def grid_maps(flat: np.ndarray, grid: tuple[int, int] | None = None) -> np.ndarray:
    """
    Turn a backbone layer as ``Backbone.forward`` gives it, (B, C, P), into (B, C, H, W).

    ``grid`` defaults to the square grid of P positions (the ONNX backbone's square input).
    """
    arr = np.asarray(flat, np.float32)
    if arr.ndim != 3:
        raise ValueError(f'expected a (batch, channels, positions) layer, got {arr.shape}')
    if grid is None:
        side = int(round(np.sqrt(arr.shape[2])))
        if side * side != arr.shape[2]:
            raise ValueError(f'{arr.shape[2]} positions are not a square grid; pass grid')
        grid = (side, side)
    if grid[0] * grid[1] != arr.shape[2]:
        raise ValueError(f'grid {grid} does not hold {arr.shape[2]} positions')
    return arr.reshape(arr.shape[0], arr.shape[1], grid[0], grid[1])


def _unit_cells(chw: np.ndarray, center: bool) -> tuple[np.ndarray, np.ndarray]:
    """(H*W, C) unit rows of a C x H x W map and the mask of cells that had any activation."""
    cells = np.asarray(chw, np.float32).reshape(chw.shape[0], -1).T
    alive = np.abs(cells).max(axis=1) > 0
    if center and alive.sum() > 1:
        cells = cells - cells[alive].mean(axis=0, keepdims=True)
    norm = np.linalg.norm(cells, axis=1, keepdims=True)
    alive &= norm[:, 0] > 1e-12
    unit = np.where(alive[:, None], cells / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
    return unit, alive


def dense_features(activation: np.ndarray, size: tuple[int, int],
                   fine: np.ndarray | None = None, center: bool = True) -> DenseFeatures:
    """
    Make the dense features of one frame.

    ``activation``: its C x H x W map of one intermediate layer; ``size``: the original image
    (width, height) in pixels; ``fine``: optionally a finer layer's C2 x (k H) x (k W) map of
    the same frame for refinement (k an integer >= 2); ``center``: subtract the frame's mean
    cell before normalising.
    """
    act = np.asarray(activation)
    if act.ndim != 3:
        raise ValueError(f'expected a C x H x W activation map, got shape {act.shape}')
    width, height = int(size[0]), int(size[1])
    if width < 1 or height < 1:
        raise ValueError(f'image size {size} must be positive (width, height)')
    _, h, w = act.shape
    unit, alive = _unit_cells(act, center)
    cells = np.flatnonzero(alive)
    rows, cols = np.divmod(cells, w)
    points = np.stack([(cols + 0.5) * (width / w), (rows + 0.5) * (height / h)], axis=1)
    fine_unit = None
    if fine is not None:
        fine = np.asarray(fine)
        if (fine.ndim != 3 or fine.shape[1] % h or fine.shape[2] % w
                or fine.shape[1] // h != fine.shape[2] // w or fine.shape[1] // h < 2):
            raise ValueError(f'fine map {fine.shape} is not an integer refinement (>= 2) of '
                             f'the {h} x {w} grid')
        fine_unit = _unit_cells(fine, center)[0].reshape(fine.shape[1], fine.shape[2], -1)
    return DenseFeatures(unit[cells], points.astype(np.float32), cells.astype(np.int64),
                         (int(h), int(w)), (width, height), fine_unit)


def dense_features_batch(coarse, sizes, fine=None, center: bool = True,
                         ) -> list[DenseFeatures]:
    """
    Dense features of a batch from the layers as ``Backbone.forward`` returns them.

    ``coarse`` (and optionally ``fine``): (B, C, P) tensors or arrays of square grids;
    ``sizes``: each frame's original (width, height).
    """
    maps = grid_maps(np.asarray(coarse))
    fines = None if fine is None else grid_maps(np.asarray(fine))
    if len(sizes) != len(maps) or (fines is not None and len(fines) != len(maps)):
        raise ValueError(f'{len(maps)} maps, {len(sizes)} sizes'
                         + ('' if fines is None else f', {len(fines)} fine maps'))
    return [dense_features(maps[b], sizes[b], None if fines is None else fines[b], center)
            for b in range(len(maps))]


def mutual_matches(query: np.ndarray, cand: np.ndarray, ratio: float = 0.9,
                   mutual: bool = True, cand_rc: np.ndarray | None = None,
                   radius: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """
    Return index arrays ``(qi, ci)`` of ratio-test (mutual) nearest neighbours of unit rows.

    With ``cand_rc`` (the candidate cells' (row, col), (m, 2)) the ratio test compares the best
    with the best cell more than ``radius`` cells away from it: activation maps are smooth, so
    the plain second best is the best's neighbour and would reject every distinctive cell.
    """
    if len(query) == 0 or len(cand) == 0:
        empty = np.zeros(0, np.int64)
        return empty, empty
    sim = query @ cand.T
    best_j = np.argmax(sim, axis=1)
    rows = np.arange(len(query))
    keep = np.ones(len(query), bool)
    if ratio < 1.0 and sim.shape[1] >= 2:
        best = sim[rows, best_j]
        if cand_rc is not None:
            second = np.where(_far_cells(cand_rc, radius)[best_j], sim, -np.inf).max(axis=1)
        else:
            second = -np.partition(-sim, 1, axis=1)[:, 1]
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * second, 0.0))
        keep = d1 < ratio * d2
    if mutual:
        keep &= np.argmax(sim, axis=0)[best_j] == rows
    qi = np.flatnonzero(keep)
    return qi, best_j[qi]


#: Far-cell masks by (cells, radius): frames of one camera and backbone keep the same cells.
_FAR_MASKS: OrderedDict[tuple[bytes, int], np.ndarray] = OrderedDict()
_FAR_LOCK = threading.Lock()


def _far_cells(cell_rc: np.ndarray, radius: int) -> np.ndarray:
    """(m, m) mask of the cell pairs more than ``radius`` cells apart (Chebyshev), cached."""
    rc = np.ascontiguousarray(cell_rc, np.int64)
    key = (rc.tobytes(), int(radius))
    with _FAR_LOCK:
        far = _FAR_MASKS.get(key)
        if far is not None:
            _FAR_MASKS.move_to_end(key)
            return far
    far = np.maximum(np.abs(rc[:, None, 0] - rc[None, :, 0]),
                     np.abs(rc[:, None, 1] - rc[None, :, 1])) > radius
    with _FAR_LOCK:
        _FAR_MASKS[key] = far
        while len(_FAR_MASKS) > 8:
            _FAR_MASKS.popitem(last=False)
    return far


def _refine(query: DenseFeatures, cand: DenseFeatures, qi: np.ndarray, ci: np.ndarray,
            ) -> tuple[np.ndarray, np.ndarray]:
    """
    Fine-grid point pairs of the coarse matches ``qi``, ``ci`` (indices into the kept cells).

    Each of a query cell's k x k sub-cells takes its most similar fine cell in the 2k x 2k
    window centred on the matched candidate cell (the coarse match may be off by half a
    cell); sub-cells without activation, or whose best is not mutual within the window, drop.
    """
    qf, cf = query.fine, cand.fine
    k = qf.shape[0] // query.grid[0]
    kc = cf.shape[0] // cand.grid[0]
    if k != kc:
        raise ValueError(f'fine maps refine the grid by {k} and {kc}: not comparable')
    qr, qc = np.divmod(query.cells[qi], query.grid[1])
    cr, cc = np.divmod(cand.cells[ci], cand.grid[1])
    sub = np.arange(k)
    # query sub-cells (m, k*k) and candidate window cells (m, 4*k*k), fine-grid coordinates
    q_rows = (qr[:, None, None] * k + sub[None, :, None]).repeat(k, 2).reshape(len(qi), -1)
    q_cols = (qc[:, None, None] * k + sub[None, None, :]).repeat(k, 1).reshape(len(qi), -1)
    win = np.arange(-(k // 2), 2 * k - k // 2)
    w_rows = (cr[:, None, None] * k + win[None, :, None]).repeat(2 * k, 2).reshape(len(ci), -1)
    w_cols = (cc[:, None, None] * k + win[None, None, :]).repeat(2 * k, 1).reshape(len(ci), -1)
    inside = ((w_rows >= 0) & (w_rows < cf.shape[0]) & (w_cols >= 0) & (w_cols < cf.shape[1]))
    w_rows, w_cols = np.clip(w_rows, 0, cf.shape[0] - 1), np.clip(w_cols, 0, cf.shape[1] - 1)
    qd = qf[q_rows, q_cols]  # (m, k*k, C2)
    cd = cf[w_rows, w_cols]  # (m, 4*k*k, C2)
    sim = np.einsum('msc,mwc->msw', qd, cd)
    sim = np.where(inside[:, None, :], sim, -np.inf)
    best_w = np.argmax(sim, axis=2)  # (m, k*k)
    best_s = np.argmax(sim, axis=1)  # (m, 4*k*k)
    mutual = np.take_along_axis(best_s, best_w, axis=1) == np.arange(k * k)[None, :]
    alive = (np.abs(qd).sum(2) > 0) & np.isfinite(np.take_along_axis(
        sim, best_w[:, :, None], axis=2)[:, :, 0])
    keep = mutual & alive
    pick_r = np.take_along_axis(w_rows, best_w, axis=1)[keep]
    pick_c = np.take_along_axis(w_cols, best_w, axis=1)[keep]
    qsx, qsy = query.size[0] / qf.shape[1], query.size[1] / qf.shape[0]
    csx, csy = cand.size[0] / cf.shape[1], cand.size[1] / cf.shape[0]
    pq = np.stack([(q_cols[keep] + 0.5) * qsx, (q_rows[keep] + 0.5) * qsy], axis=1)
    pc = np.stack([(pick_c + 0.5) * csx, (pick_r + 0.5) * csy], axis=1)
    return pq, pc


def _ransac(pq: np.ndarray, pc: np.ndarray, params: DenseParams, threshold: float,
            ) -> np.ndarray:
    """Inlier mask of the RANSAC model; all False when no model fits."""
    try:
        if params.model == 'fundamental':
            _, mask = cv2.findFundamentalMat(pq, pc, cv2.USAC_MAGSAC, threshold,
                                             params.confidence, params.ransac_iters)
        else:
            _, mask = cv2.findHomography(pq, pc, cv2.USAC_MAGSAC, threshold,
                                         maxIters=params.ransac_iters,
                                         confidence=params.confidence)
    except cv2.error:
        # USAC asserts when every minimal sample is degenerate (e.g. collinear grid points):
        # no model, so nothing is verified.
        mask = None
    if mask is None or mask.size != len(pq):
        return np.zeros(len(pq), bool)
    return mask.reshape(-1).astype(bool)


def spread(points: np.ndarray, size: tuple[int, int], grid: int) -> float:
    """Fraction of a ``grid`` x ``grid`` partition of an image that ``points`` occupy."""
    if len(points) == 0:
        return 0.0
    col = np.clip((points[:, 0] * grid / size[0]).astype(np.int64), 0, grid - 1)
    row = np.clip((points[:, 1] * grid / size[1]).astype(np.int64), 0, grid - 1)
    occupied = np.count_nonzero(np.bincount(row * grid + col, minlength=grid * grid))
    return occupied / float(grid * grid)


def dense_evidence(query: DenseFeatures, cand: DenseFeatures,
                   params: DenseParams = DenseParams(), fit_all: bool = True) -> DenseEvidence:
    """
    Verify one pair on dense features; return the full evidence.

    ``fit_all`` False: a pair with fewer tentative matches than the inliers it needs is
    rejected without RANSAC (its inliers reported as 0), the verifier's yes/no.
    """
    t0 = time.perf_counter()
    least = DENSE_MODELS[params.model]

    def done(status: str, **kw) -> DenseEvidence:
        return DenseEvidence(status, model=params.model,
                             time_ms=(time.perf_counter() - t0) * 1e3, **kw)

    if (min(query.grid) < MIN_GRID_SIDE or min(cand.grid) < MIN_GRID_SIDE
            or len(query) < least or len(cand) < least):
        return done(NOT_VERIFIABLE)
    if query.descriptors.shape[1] != cand.descriptors.shape[1]:
        raise ValueError(f'descriptors of {query.descriptors.shape[1]} and '
                         f'{cand.descriptors.shape[1]} channels: not the same layer')
    cand_rc = np.stack(np.divmod(cand.cells, cand.grid[1]), axis=1)
    qi, ci = mutual_matches(query.descriptors, cand.descriptors, params.ratio, params.mutual,
                            cand_rc if params.ratio_radius else None, params.ratio_radius)
    coarse = len(qi)
    refined = params.refine and query.fine is not None and cand.fine is not None
    if refined and coarse:
        pq, pc = _refine(query, cand, qi, ci)
    else:
        pq, pc = query.points[qi].astype(np.float64), cand.points[ci].astype(np.float64)
    cw, ch = query.cell_size(fine=refined)
    threshold = params.ransac_px or params.ransac_cells * 0.5 * (cw + ch)
    # RANSAC runs even when there are fewer matches than min_inliers (unless not fit_all):
    # the inlier count is the evidence a calibration (calibrate_min_inliers) needs.
    if len(pq) < least or (not fit_all and len(pq) < params.needed_inliers(refined)):
        return done(REJECTED, matches=len(pq), coarse_matches=coarse, threshold_px=threshold,
                    refined=refined)
    pq, pc = np.ascontiguousarray(pq, np.float64), np.ascontiguousarray(pc, np.float64)
    # The candidate's points are rescaled to the query's image so that one pixel threshold
    # holds in both (the two frames may come from cameras of different resolution).
    scale = np.array([query.size[0] / cand.size[0], query.size[1] / cand.size[1]])
    pc_q = pc * scale
    inl = _ransac(pq, pc_q, params, threshold)
    n_in = int(inl.sum())
    occupied = min(spread(pq[inl], query.size, params.spread_grid),
                   spread(pc[inl], cand.size, params.spread_grid))
    ok = n_in >= params.needed_inliers(refined) and occupied >= params.min_spread
    return done(VERIFIED if ok else REJECTED, matches=len(pq), coarse_matches=coarse,
                inliers=n_in, spread=occupied, threshold_px=threshold, refined=refined,
                query_points=pq[inl], cand_points=pc[inl])


def verify_dense(query: DenseFeatures, cand: DenseFeatures,
                 params: DenseParams = DenseParams()) -> PairResult:
    """
    Verify one pair on dense features; return the same PairResult the ORB path returns.

    Like the ORB path, a pair with too few tentative matches to verify is not fitted.
    """
    return dense_evidence(query, cand, params, fit_all=False).result()


def calibrate_min_inliers(far_inliers, margin: int = 1) -> int:
    """
    Return the fewest inliers that no pair of ``far_inliers`` reaches.

    ``far_inliers``: inlier counts of pairs known to show different places (e.g. >= 10 frames
    apart on a calibration pair). ``margin`` is added to their maximum: 1 is the smallest
    threshold with no false pair in the sample; a larger margin buys precision on places the
    sample does not hold.
    """
    far = np.asarray(list(far_inliers), np.int64)
    if far.size == 0:
        raise ValueError('calibrate_min_inliers needs the inliers of at least one far pair')
    return int(far.max()) + max(1, int(margin))
