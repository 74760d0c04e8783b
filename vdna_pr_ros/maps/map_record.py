"""What a map keeps for the matching stage: entry statistics and calibrated thresholds."""

from __future__ import annotations

from vdna_pr_ros.errors import ArtefactFormatError
from vdna_pr_ros.maps.domain_stats import DomainStats
from vdna_pr_ros.maps.map_db import MapDatabase

#: The score whose threshold ``vdna-pr-eval --target-precision`` calibrates.
CALIBRATED_SCORE = 'ratio'
#: The ratio threshold for 99 % precision with the default matching settings, calibrated on
#: the Nordland training part (summer map, winter queries, frames images-14250..19040, +-1)
#: by ``python bench/study_matching.py --pair nordland_cal ...`` (README): what maps that
#: carry no calibrated threshold of their own are accepted with.
DEFAULT_RATIO = 0.964
#: The ratio threshold for 100 % precision on the same pair and settings, without
#: verification: what the loop-closure decision falls back to when verification cannot run
#: (``vdna_pr_ros.matching.decision``), for maps that carry no threshold of their own. On
#: that pair it equals the 99 % threshold: no wrong window there has a ratio below 0.964.
DEFAULT_FALLBACK_RATIO = 0.964
#: The confidence model fitted on the same pair (``vdna_pr_ros.matching.confidence``).
DEFAULT_CONFIDENCE = {'model': 'logistic', 'feature': 'log_ratio', 'intercept': -1.158,
                      'slope': -54.615}


def attach_statistics(db: MapDatabase, normalisation: str) -> DomainStats | None:
    """Compute the entries' statistics for ``normalisation`` and store them in ``db``."""
    if normalisation == 'none' or not len(db):
        db.normalisation = None
        return None
    stats = DomainStats.from_descriptors(db.descriptors, normalisation)
    db.normalisation = stats.to_record()
    return stats


def stored_statistics(db: MapDatabase) -> DomainStats | None:
    """Return the statistics stored in the map (None when it has none)."""
    if db.normalisation is None:
        return None
    try:
        return DomainStats.from_record(*db.normalisation)
    except (KeyError, TypeError, ValueError) as err:
        raise ArtefactFormatError(f'map {db.map_id}: its normalisation statistics are damaged '
                                  f'({err}); rebuild the map with vdna-pr-map') from err


def calibrated_ratio(db: MapDatabase | None) -> float:
    """Return the ratio threshold calibrated into the map, else :data:`DEFAULT_RATIO`."""
    if db is None or db.acceptance.get('score') != CALIBRATED_SCORE:
        return DEFAULT_RATIO
    try:
        return float(db.acceptance['threshold'])
    except (KeyError, TypeError, ValueError) as err:
        raise ArtefactFormatError(f'map {db.map_id}: its acceptance record '
                                  f'{db.acceptance!r} has no usable threshold') from err


def calibrated_closure(db: MapDatabase | None) -> tuple[float, dict]:
    """
    Return the map's fallback ratio threshold and confidence record, else the defaults.

    Maps calibrated before these existed carry only ``threshold``: they get the defaults.
    """
    record = db.acceptance if db is not None else {}
    if record.get('score') != CALIBRATED_SCORE:
        record = {}
    try:
        fallback = float(record.get('fallback_threshold', DEFAULT_FALLBACK_RATIO))
    except (TypeError, ValueError) as err:
        raise ArtefactFormatError(f'map {db.map_id}: its acceptance record has no usable '
                                  f'fallback_threshold ({record!r})') from err
    confidence = record.get('confidence', DEFAULT_CONFIDENCE)
    if not isinstance(confidence, dict):
        raise ArtefactFormatError(f'map {db.map_id}: its acceptance record has no usable '
                                  f'confidence model ({record!r})')
    return fallback, dict(confidence)
