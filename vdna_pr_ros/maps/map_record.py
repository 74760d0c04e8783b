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
