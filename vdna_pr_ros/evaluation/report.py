"""
Evaluation results files (JSON, versioned schema) and a plain-text summary table.

Schema version 1 (:data:`SCHEMA_VERSION`); one JSON object per method and dataset:

- ``schema_version`` (int): 1.
- ``kind`` (str): ``'vdna_pr_ros.eval_results'``.
- ``created_utc`` (str): ISO-8601 UTC time the results were assembled.
- ``method`` (str): method name, e.g. ``'vdna-pr'``, ``'vdna-quantile'``.
- ``descriptor`` (object): the descriptor configuration (backbone, VDNA, encoder fields...).
- ``dataset`` (str): dataset name.
- ``map_source`` / ``query_source`` (str): where the map and the queries came from.
- ``ground_truth`` (str): how positives were defined, e.g. ``'frame tolerance +-2'``.
- ``counts`` (object): ``map_entries``, ``queries``, ``queries_with_positive``,
  ``queries_without_positive`` (ints).
- ``recall`` (object): ``ns`` (list of N); ``all_queries`` and ``with_positive``: objects
  mapping str(N) to Recall@N in [0, 1] over all queries / over queries with >= 1 positive;
  ``num_queries``, ``num_with_positive``, ``num_without_positive``.
- ``pr`` (object): ``auc`` (average precision, see :mod:`.recall`), ``auc_kind``
  (``'average_precision'``), ``recall_at_100_precision``, ``num_with_positive``, and the
  curve: ``thresholds``, ``precision``, ``recall`` (lists, ascending threshold).
- ``per_query`` (object): ``top_k_indices`` (list of lists of map indices, best first,
  -1 = no entry), ``top_k_distances`` (same shape, floats; null where not finite),
  ``first_correct_rank`` (0-based rank of the first positive, -1 if none in the top k).
- ``precision`` (object, optional: with domain normalisation / sequence matching /
  acceptance): ``score`` (the acceptance score swept: ``'ratio'``, the ratio test's value
  where k-of-m agreement holds, 2 where it does not),
  ``operating_point`` (``accepted``, ``accepted_correct``, ``accepted_fraction``,
  ``precision``, ``recall`` of the accepted best matches), ``recall_at_100_precision``,
  ``recall_at_99_precision`` and the score thresholds giving them
  (``threshold_at_100_precision``, ``threshold_at_99_precision``; null when unreachable);
  ``per_query``: ``score``, ``accepted``, ``sequence_score``, ``consistency``, ``depth``
  (lists, one per query: ``depth`` is how many windows the sequence scores aggregate) and
  ``speeds`` (list of lists like ``top_k_indices``: each candidate's path speed ratio);
  see :mod:`.precision`.
- ``timing`` (object): str -> seconds (float), e.g. ``map_build_s``, ``query_s``,
  ``per_query_ms``.
- ``extra`` (object): free-form additions (never needed to read the file).
"""

from __future__ import annotations

from datetime import datetime, timezone
import json
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from vdna_pr_ros.artefacts import atomic_path
from vdna_pr_ros.errors import ArtefactFormatError, DatasetError
from vdna_pr_ros.evaluation.recall import PrCurve, RecallResult

SCHEMA_VERSION = 1
RESULTS_KIND = 'vdna_pr_ros.eval_results'


def _finite_or_none(values: np.ndarray) -> list:
    """Return nested lists of floats with non-finite values replaced by None."""
    arr = np.asarray(values, dtype=np.float64)
    obj = arr.astype(object)
    obj[~np.isfinite(arr)] = None
    return obj.tolist()


def _jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays and paths inside ``value`` into JSON types."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def make_results(*, method: str, dataset: str, map_source: str, query_source: str,
                 recall: RecallResult, pr: PrCurve, ranked_indices: np.ndarray,
                 ranked_distances: np.ndarray, num_map: int, ground_truth: str = '',
                 descriptor: dict | None = None, timing: dict | None = None,
                 extra: dict | None = None, precision: dict | None = None) -> dict:
    """Assemble a results object of the schema in the module docstring."""
    ranked = np.asarray(ranked_indices, dtype=np.int64)
    dist = np.asarray(ranked_distances, dtype=np.float64)
    if ranked.shape != dist.shape or ranked.shape[0] != recall.num_queries:
        raise DatasetError(f'results: ranked indices {ranked.shape!r} and distances '
                           f'{dist.shape!r} must both be ({recall.num_queries}, k)')
    out = {
        'schema_version': SCHEMA_VERSION,
        'kind': RESULTS_KIND,
        'created_utc': datetime.now(timezone.utc).isoformat(timespec='seconds'),
        'method': method,
        'descriptor': _jsonable(dict(descriptor or {})),
        'dataset': dataset,
        'map_source': str(map_source),
        'query_source': str(query_source),
        'ground_truth': ground_truth,
        'counts': {'map_entries': int(num_map), 'queries': recall.num_queries,
                   'queries_with_positive': recall.num_with_positive,
                   'queries_without_positive': recall.num_without_positive},
        'recall': recall.to_dict(),
        'pr': _jsonable(pr.to_dict()),
        'per_query': {'top_k_indices': ranked.tolist(),
                      'top_k_distances': _finite_or_none(dist),
                      'first_correct_rank': recall.first_correct_rank.tolist()},
        'timing': _jsonable(dict(timing or {})),
        'extra': _jsonable(dict(extra or {})),
    }
    if precision is not None:
        out['precision'] = _jsonable(dict(precision))
    return out


def write_results_json(path: str | Path, results: dict) -> Path:
    """Write ``results`` (from :func:`make_results`) atomically as JSON; return the path."""
    if results.get('kind') != RESULTS_KIND or results.get('schema_version') != SCHEMA_VERSION:
        raise ArtefactFormatError(
            f'refusing to write {str(path)!r}: results lack kind {RESULTS_KIND!r} / '
            f'schema_version {SCHEMA_VERSION}; build them with make_results()')
    path = Path(path)
    text = json.dumps(_jsonable(results), indent=1, allow_nan=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text + '\n')
    return path


def load_results_json(path: str | Path) -> dict:
    """Read a results file, checking its kind and schema version."""
    path = Path(path)
    if not path.is_file():
        raise ArtefactFormatError(f'results file {str(path)!r} does not exist')
    try:
        results = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ArtefactFormatError(f'{str(path)!r} is not valid JSON ({err})') from err
    if not isinstance(results, dict) or results.get('kind') != RESULTS_KIND:
        raise ArtefactFormatError(f'{str(path)!r} is not a vdna_pr_ros results file '
                                  f'(kind {RESULTS_KIND!r} expected)')
    if results.get('schema_version') != SCHEMA_VERSION:
        raise ArtefactFormatError(
            f'{str(path)!r}: results schema version {results.get("schema_version")!r}, this '
            f'vdna_pr_ros reads version {SCHEMA_VERSION}; re-run the evaluation')
    return results


def format_table(results: dict | Sequence[dict], ns: Iterable[int] | None = None) -> str:
    """
    Return a plain-text table: one row per results object, Recall@N in percent.

    R@N columns use the queries with >= 1 positive as denominator; ``R@1 all`` uses all
    queries; ``AP`` is the PR-curve average precision.
    """
    rows = [results] if isinstance(results, dict) else list(results)
    if not rows:
        return '(no results)'
    ns = list(ns) if ns is not None else [int(n) for n in rows[0]['recall']['ns']]
    header = ['method', 'dataset', 'queries'] + [f'R@{n}' for n in ns] + ['R@1 all', 'AP']
    with_precision = any('precision' in r for r in rows)
    if with_precision:
        header += ['accepted', 'P(acc)', 'R@100%P', 'R@99%P']
    body = []
    for r in rows:
        rec, counts = r['recall'], r['counts']
        pos = rec['with_positive']
        cells = [r['method'], r['dataset'],
                 f"{counts['queries_with_positive']}/{counts['queries']}"]
        cells += [f'{100 * pos[str(n)]:.1f}' if str(n) in pos else '-' for n in ns]
        cells += [f"{100 * rec['all_queries'].get('1', float('nan')):.1f}",
                  f"{r['pr']['auc']:.3f}"]
        if with_precision:
            cells += _precision_cells(r.get('precision'))
        body.append(cells)
    widths = [max(len(str(c)) for c in col) for col in zip(header, *body)]

    def line(cells: list) -> str:
        return '  '.join(str(c).ljust(w) if i < 2 else str(c).rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths)))
    rule = '-' * len(line(header))
    note = 'R@N: % of queries with >= 1 positive; R@1 all: % of all queries; AP: PR area'
    if with_precision:
        note += ('\naccepted: % of queries accepted; P(acc): % of them correct; R@100%P / '
                 'R@99%P: recall at 100 % / 99 % precision over the acceptance score')
    return '\n'.join([line(header), rule, *(line(c) for c in body), rule, note])


def _precision_cells(block: dict | None) -> list[str]:
    if not block:
        return ['-'] * 4
    op = block['operating_point']
    return [f"{100 * op['accepted_fraction']:.1f}", f"{100 * op['precision']:.1f}",
            f"{100 * block['recall_at_100_precision']:.1f}",
            f"{100 * block['recall_at_99_precision']:.1f}"]
