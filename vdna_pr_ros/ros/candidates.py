"""
The versioned JSON document of one window (deprecated: ``~/candidates_json``).

The node publishes its answer as typed messages (``vdna_pr_msgs/PlaceCandidates`` on
``~/candidates``, ``vdna_pr_msgs/LoopClosure`` on ``~/loop_closures``, see
:mod:`vdna_pr_ros.ros.typed_messages`), made from this document. With ``node.publish_json``
it also publishes the document itself as ``std_msgs/String`` on ``~/candidates_json``, for one
more version. Version 5 (``schema_version: 5``)::

    {
      "schema": "vdna_pr_ros/candidates",
      "schema_version": 5,
      "header": {"stamp": {"sec": 1600000012, "nanosec": 250000000},
                 "stamp_ns": 1600000012250000000, "frame_id": "camera"},
      "window": {"length": 5, "stamps_ns": [...5 ints, oldest first...]},
      "map": {"id": "3f2a...", "version": 17, "size": 200, "searched": 200, "frame_id": "map"},
      "method": "vdna-quantile",
      "metric": "l2",
      "matching": {"normalisation": "center", "sequence_length": 10, "depth": 10,
                   "speed_min": 0.8, "speed_max": 1.25},
      "acceptance": {"sequence_score": 0.41, "ratio": 0.62, "consistency": 1,
                     "accept_score": 1.0, "accept_ratio": 0.8, "agree_k": 1, "agree_m": 1,
                     "accept_distance": 0.0},
      "accept_distance": 0.0,
      "accepted": true,
      "candidates": [
        {"rank": 1, "entry": 49, "stamp_ns": 1600000012250000000, "distance": 0.031,
         "sequence_score": 0.41, "speed": 1.0, "accepted": true, "origin": "map",
         "pose": {"position": {"x": 1.0, "y": 2.0, "z": 0.0},
                  "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
         "verification": {"status": "verified", "verified": true, "matches": 141,
                          "inliers": 97, "inlier_ratio": 0.688, "model": "essential",
                          "relative_pose": {"rotation": {"x": 0.01, "y": 0.13, "z": 0.0,
                                                         "w": 0.99},
                                            "translation_direction": {"x": 0.97, "y": 0.02,
                                                                      "z": 0.24},
                                            "scale": "unknown"},
                          "frame_offset": 0, "map_entry": 49,
                          "query_stamp_ns": 1600000012250000000}},
        ...
      ],
      "verification": {"enabled": true, "features": "orb", "min_inliers": 20,
                       "reranked": true, "verified": true, "intrinsics": true},
      "loop_closure": {"loop_closure": true, "decided_by": "verification", "verifier": "orb",
                       "confidence": 0.97, "origin": "map", "query_stamp_ns": 1600000012250000000,
                       "map_entry": 49, "map_stamp_ns": 1600000012250000000, "frame_offset": 0},
      "latency_ms": {"decode": 2.1, "backbone": 95.0, ..., "total": 130.2}
    }

Field meanings:

* ``header``: the query image's header (the newest frame of the window).
* ``window.stamps_ns``: header stamps of the window's frames, oldest first.
* ``map.id`` / ``map.version``: the map's identity and its revision (it grows by one with every
  entry added online); ``map.size``: entries; ``map.searched``: entries the query could match
  (online loop closure leaves out the recent past).
* ``matching``: the domain normalisation and the sequence matching in force; ``depth`` is how
  many consecutive windows the scores aggregate now (fewer than ``sequence_length`` just after
  a start or a window reset).
* ``candidates``: best sequence score first, at most ``node.top_k``; ``entry`` is the map entry
  index, ``stamp_ns`` the stamp of that entry's newest frame, ``sequence_score`` the mean
  relative distance along the best path through the recent windows (in [0, 1], lower is
  better), ``speed`` that path's speed ratio, ``distance`` this window's own L2 distance to the
  entry in the normalised space (``metric``; null when the entry is not among this window's
  nearest, i.e. it ranks by its sequence only), ``origin`` ``"map"`` (prebuilt), ``"online"``
  (added by this node) or ``"store"`` (the shared map store, ``node.map_store``; such
  candidates also carry ``robot`` and ``session``, ``entry`` is the store's id; up to
  ``node.top_k`` of them follow the map's candidates, with ``sequence_score`` 1: the sequence
  stage covers the node's own map only), ``pose`` the entry's pose in ``map.frame_id`` or
  null when unknown.
* ``acceptance``: the best candidate's ``sequence_score``, ``ratio`` (its score over the best
  score outside its neighbourhood; lower = more distinctive), ``consistency`` (how many of the
  last ``agree_m`` detections it agrees with), and the thresholds in force.
* ``accepted``: the precision-oriented decision on the best candidate (sequence score <=
  ``accept_score``, ratio <= ``accept_ratio``, consistency >= ``agree_k``, and, when
  ``accept_distance`` > 0, its distance <= ``accept_distance``); only the best candidate can
  carry ``accepted: true``. With store candidates only (no map entry searchable) the best is
  accepted when ``accept_distance`` > 0 and its distance is within it. ``candidates`` is
  empty while no entry is searchable.
* ``latency_ms``: processing time per stage, from the message's arrival in the node to the
  publication of this document (``total``); ``verify`` is the geometric verification.
* ``candidates[].verification`` (new in v2): ``status`` is ``verified`` (at least
  ``verification.min_inliers`` RANSAC inliers), ``rejected``, ``not_available`` (the entry has
  no local features, e.g. a map built without them), ``not_verifiable`` (an image too small or
  featureless, e.g. 64x32), ``skipped`` (the time budget per frame was spent, or the verifier
  was still busy with an older window) or ``off`` (verification disabled, beyond
  ``verify.top_k``, or after a verified candidate: ``verify.stop_at_verified``); ``matches``
  tentative matches after the ratio test and cross-check, ``inliers`` and ``inlier_ratio`` of
  the RANSAC model (``fundamental`` without intrinsics, ``essential`` with them).
  ``relative_pose`` (null unless verified with intrinsics): a point ``X_q`` in the query camera
  frame is ``R X_q + t`` in the map entry's camera frame (OpenCV camera axes), ``rotation`` a
  quaternion, ``translation_direction`` the unit ``t``; its length (``scale``) is unknown from
  two views. ``frame_offset`` (new in v3): which of the frame pairs the candidate claims this
  is: the query frame ``frame_offset`` frames before the newest (``query_stamp_ns``, new in v4;
  inside the window while ``frame_offset`` < L, else a frame of the sequence's earlier windows)
  against the map frame the candidate pairs it with (the window's: as many frames before the
  entry's newest; the sequence's: on the candidate's matched path, see
  ``vdna_pr_ros.verification.window``). The verifier tries the newest pair first, then older
  ones, and stops at the first verified; an unverified candidate reports its best pair.
  ``map_entry`` is the map entry whose newest frame that map frame is (``entry`` itself at
  offset 0; null when that frame is not a map entry's). ``relative_pose`` relates those two
  frames: a back-end adds the loop constraint between the query frame ``query_stamp_ns`` and
  the map entry ``map_entry``. ``verifier`` (optional): the cascade's verifier that gave the
  outcome, ``orb``/``sift`` or ``dense`` (frames too small for local features verified on the
  backbone's activation grids, ``verify.dense``: then verified means at least
  ``verify.dense_min_pairs`` of the newest ``verify.dense_pairs`` pairs are, and the pair
  reported is the newest of them; no ``relative_pose``).
* ``verification`` (new in v2): the settings, whether candidates were re-ranked (verified
  first, by inliers; otherwise by distance) and whether the first candidate is verified
  (``verified``: what a SLAM back-end should require before adding a loop constraint).

* ``loop_closure`` (new in v5): the loop-closure decision on the window
  (:class:`~vdna_pr_ros.matching.decision.LoopDecision`): ``loop_closure`` (accepted and, with
  verification on, verified, as ``vdna_pr_ros.matching.decision`` details: a SLAM back-end
  adds these), ``decided_by`` (one of
  :data:`~vdna_pr_ros.matching.decision.EVIDENCE`), ``verifier`` (``''`` when none counted),
  ``confidence`` (calibrated probability in [0, 1]; null while the map carries no
  calibration). For a loop closure it also names the two frames the constraint joins (null
  otherwise): the best candidate's verifying pair when that pair's map frame is a map entry's
  (``query_stamp_ns``, ``map_entry`` with its newest frame's stamp ``map_stamp_ns``,
  ``frame_offset``), else the window's newest frame and the best candidate's entry (offset 0);
  ``origin`` is the best candidate's.

Version 1 ranked by single-window distance and accepted on ``accept_distance`` alone.
Version 2 verified the newest frames only and had no ``frame_offset`` / ``map_entry``.
Version 3 tried the window's pairs only and had no ``query_stamp_ns``.
Version 4 had no ``loop_closure`` block and no ``homography`` model.
A later, incompatible change increments ``schema_version``; consumers should check it.
:data:`JSON_SCHEMA` is the same contract as a JSON Schema (draft 2020-12) document, and
:func:`validate` checks a parsed document against it without third-party packages.
"""

from __future__ import annotations

import json
import math
from typing import Any, Callable, Sequence

from vdna_pr_ros.matching.decision import EVIDENCE, LoopDecision
from vdna_pr_ros.pipeline.run_records import WindowOutput

SCHEMA_NAME = 'vdna_pr_ros/candidates'
SCHEMA_VERSION = 5
ORIGINS = ('map', 'online', 'store')
STATUSES = ('verified', 'rejected', 'not_available', 'not_verifiable', 'skipped', 'off')
#: Verification models (``None``: no model was fitted).
MODELS = ('fundamental', 'essential', 'homography')

_INT = {'type': 'integer'}
_NUM = {'type': 'number'}
_STR = {'type': 'string'}
_XYZ = {'type': 'object', 'required': ['x', 'y', 'z'],
        'properties': {'x': _NUM, 'y': _NUM, 'z': _NUM}}
_XYZW = {'type': 'object', 'required': ['x', 'y', 'z', 'w'],
         'properties': {'x': _NUM, 'y': _NUM, 'z': _NUM, 'w': _NUM}}
_POSE = {'type': ['object', 'null'], 'required': ['position', 'orientation'],
         'properties': {'position': _XYZ, 'orientation': _XYZW}}
_UNIT = {'type': 'number', 'minimum': 0}
_RELATIVE_POSE = {
    'type': ['object', 'null'], 'required': ['rotation', 'translation_direction', 'scale'],
    'properties': {'rotation': _XYZW, 'translation_direction': _XYZ,
                   'scale': {'const': 'unknown'}}}
_VERIFICATION = {
    'type': 'object',
    'required': ['status', 'verified', 'matches', 'inliers', 'inlier_ratio', 'model',
                 'relative_pose', 'frame_offset', 'map_entry', 'query_stamp_ns'],
    'properties': {'status': {'enum': list(STATUSES)}, 'verified': {'type': 'boolean'},
                   'matches': {'type': 'integer', 'minimum': 0},
                   'inliers': {'type': 'integer', 'minimum': 0},
                   'inlier_ratio': {'type': 'number', 'minimum': 0},
                   'model': {'enum': [*MODELS, None]},
                   'relative_pose': _RELATIVE_POSE,
                   'frame_offset': {'type': 'integer', 'minimum': 0},
                   'map_entry': {'type': ['integer', 'null'], 'minimum': 0},
                   'query_stamp_ns': {'type': ['integer', 'null']},
                   'verifier': {'enum': ['', 'orb', 'sift', 'dense']}}}
_CANDIDATE = {
    'type': 'object',
    'required': ['rank', 'entry', 'stamp_ns', 'distance', 'sequence_score', 'speed', 'accepted',
                 'origin', 'pose', 'verification'],
    'properties': {'rank': {'type': 'integer', 'minimum': 1},
                   'entry': {'type': 'integer', 'minimum': 0}, 'stamp_ns': _INT,
                   'distance': {'type': ['number', 'null'], 'minimum': 0},
                   'sequence_score': _UNIT, 'speed': _UNIT, 'accepted': {'type': 'boolean'},
                   'origin': {'enum': list(ORIGINS)}, 'pose': _POSE,
                   'robot': _STR, 'session': _STR, 'verification': _VERIFICATION}}
_MATCHING = {'type': 'object',
             'required': ['normalisation', 'sequence_length', 'depth', 'speed_min', 'speed_max'],
             'properties': {'normalisation': _STR,
                            'sequence_length': {'type': 'integer', 'minimum': 1},
                            'depth': {'type': 'integer', 'minimum': 0},
                            'speed_min': _UNIT, 'speed_max': _UNIT}}
_ACCEPTANCE = {'type': 'object',
               'required': ['sequence_score', 'ratio', 'consistency', 'accept_score',
                            'accept_ratio', 'agree_k', 'agree_m', 'accept_distance'],
               'properties': {'sequence_score': _UNIT, 'ratio': _UNIT,
                              'consistency': {'type': 'integer', 'minimum': 0},
                              'accept_score': _UNIT, 'accept_ratio': _UNIT,
                              'agree_k': {'type': 'integer', 'minimum': 1},
                              'agree_m': {'type': 'integer', 'minimum': 1},
                              'accept_distance': _UNIT}}

_NULL_INT = {'type': ['integer', 'null']}
_LOOP_CLOSURE = {
    'type': 'object',
    'required': ['loop_closure', 'decided_by', 'verifier', 'confidence', 'origin',
                 'query_stamp_ns', 'map_entry', 'map_stamp_ns', 'frame_offset'],
    'properties': {'loop_closure': {'type': 'boolean'}, 'decided_by': {'enum': list(EVIDENCE)},
                   'verifier': _STR,
                   'confidence': {'type': ['number', 'null'], 'minimum': 0},
                   'origin': {'enum': [*ORIGINS, None]}, 'query_stamp_ns': _NULL_INT,
                   'map_entry': _NULL_INT, 'map_stamp_ns': _NULL_INT,
                   'frame_offset': {'type': ['integer', 'null'], 'minimum': 0}}}

#: The v5 contract as a JSON Schema document (for consumers that use a validator library).
JSON_SCHEMA: dict = {
    '$schema': 'https://json-schema.org/draft/2020-12/schema',
    'title': 'vdna_pr_ros place-recognition candidates',
    'type': 'object',
    'required': ['schema', 'schema_version', 'header', 'window', 'map', 'method', 'metric',
                 'matching', 'acceptance', 'accept_distance', 'accepted', 'candidates',
                 'verification', 'loop_closure', 'latency_ms'],
    'properties': {
        'schema': {'const': SCHEMA_NAME},
        'schema_version': {'const': SCHEMA_VERSION},
        'header': {'type': 'object', 'required': ['stamp', 'stamp_ns', 'frame_id'],
                   'properties': {'stamp': {'type': 'object', 'required': ['sec', 'nanosec'],
                                            'properties': {'sec': _INT, 'nanosec': _INT}},
                                  'stamp_ns': _INT, 'frame_id': _STR}},
        'window': {'type': 'object', 'required': ['length', 'stamps_ns'],
                   'properties': {'length': {'type': 'integer', 'minimum': 1},
                                  'stamps_ns': {'type': 'array', 'items': _INT}}},
        'map': {'type': 'object', 'required': ['id', 'version', 'size', 'searched', 'frame_id'],
                'properties': {'id': _STR, 'version': _INT,
                               'size': {'type': 'integer', 'minimum': 0},
                               'searched': {'type': 'integer', 'minimum': 0},
                               'frame_id': _STR}},
        'method': _STR,
        'metric': {'const': 'l2'},
        'matching': _MATCHING,
        'acceptance': _ACCEPTANCE,
        'accept_distance': {'type': 'number', 'minimum': 0},
        'accepted': {'type': 'boolean'},
        'candidates': {'type': 'array', 'items': _CANDIDATE},
        'verification': {'type': 'object',
                         'required': ['enabled', 'features', 'min_inliers', 'reranked',
                                      'verified', 'intrinsics'],
                         'properties': {'enabled': {'type': 'boolean'}, 'features': _STR,
                                        'min_inliers': _INT, 'reranked': {'type': 'boolean'},
                                        'verified': {'type': 'boolean'},
                                        'intrinsics': {'type': 'boolean'}}},
        'loop_closure': _LOOP_CLOSURE,
        'latency_ms': {'type': 'object', 'additionalProperties': _NUM},
    },
}


def stamp_dict(stamp_ns: int) -> dict:
    """Split nanoseconds into a ``builtin_interfaces/Time``-like ``{sec, nanosec}``."""
    return {'sec': int(stamp_ns) // 1_000_000_000, 'nanosec': int(stamp_ns) % 1_000_000_000}


def pose_dict(pose: Sequence[float] | None) -> dict | None:
    """``[x, y, z]`` or ``[x, y, z, qx, qy, qz, qw]`` to the schema's pose, None when unknown."""
    if pose is None:
        return None
    values = [float(v) for v in pose]
    if len(values) < 3 or not all(math.isfinite(v) for v in values[:3]):
        return None
    quat = values[3:7] if len(values) >= 7 and all(map(math.isfinite, values[3:7])) \
        else [0.0, 0.0, 0.0, 1.0]
    return {'position': dict(zip('xyz', values[:3])), 'orientation': dict(zip('xyzw', quat))}


#: ``verification`` of a candidate nobody verified.
NOT_VERIFIED = {'status': 'off', 'verified': False, 'matches': 0, 'inliers': 0,
                'inlier_ratio': 0.0, 'model': None, 'relative_pose': None, 'frame_offset': 0,
                'map_entry': None, 'query_stamp_ns': None}


def verification_info(enabled: bool = False, features: str = 'none', min_inliers: int = 0,
                      reranked: bool = False, intrinsics: bool = False) -> dict:
    """Return the document's ``verification`` block (``verified`` is filled in later)."""
    return {'enabled': bool(enabled), 'features': str(features),
            'min_inliers': int(min_inliers), 'reranked': bool(reranked), 'verified': False,
            'intrinsics': bool(intrinsics)}


#: Looks up the stamp of a map entry's newest frame (None: unknown).
EntryStamp = Callable[[int], 'int | None']


def _joined_pair(best: dict, stamp_ns: int,
                 entry_stamp: EntryStamp | None) -> tuple[int, int, int | None, int]:
    """Return (query stamp, map entry, its stamp, frame offset) a loop closure joins."""
    check = best['verification']
    if check['query_stamp_ns'] is not None and check['map_entry'] is not None:
        entry = int(check['map_entry'])
        if entry == best['entry']:
            map_stamp = best['stamp_ns']
        else:
            map_stamp = entry_stamp(entry) if entry_stamp is not None else None
        return (int(check['query_stamp_ns']), entry,
                None if map_stamp is None else int(map_stamp), int(check['frame_offset']))
    return int(stamp_ns), best['entry'], best['stamp_ns'], 0


def closure_block(closure: LoopDecision | None, ranked: Sequence[dict], stamp_ns: int,
                  entry_stamp: EntryStamp | None = None) -> dict:
    """
    Return the document's ``loop_closure`` block (see the module docstring).

    ``ranked``: the document's candidates; ``entry_stamp`` finds the stamp of a verifying
    pair's map entry other than the best candidate's own.
    """
    closure = closure or LoopDecision(False, False, 'none')
    confidence = float(closure.confidence)
    block = {'loop_closure': bool(closure.loop_closure and ranked),
             'decided_by': str(closure.decided_by), 'verifier': str(closure.verifier),
             'confidence': confidence if math.isfinite(confidence) else None,
             'origin': None, 'query_stamp_ns': None, 'map_entry': None, 'map_stamp_ns': None,
             'frame_offset': None}
    if block['loop_closure']:
        best = ranked[0]
        block['origin'] = best['origin']
        pair = _joined_pair(best, stamp_ns, entry_stamp)
        block.update(zip(('query_stamp_ns', 'map_entry', 'map_stamp_ns', 'frame_offset'), pair))
    return block


def make_document(*, stamp_ns: int, frame_id: str, window_stamps: Sequence[int],
                  map_info: dict, method: str, matching: dict, acceptance: dict,
                  accepted: bool, candidates: Sequence[dict], latency_ms: dict,
                  verification: dict | None = None, closure: LoopDecision | None = None,
                  entry_stamp: EntryStamp | None = None) -> dict:
    """
    Assemble a v4 document.

    ``candidates`` (best first) hold entry, stamp_ns, distance (or None), sequence_score,
    speed, origin, pose and optionally ``verification`` (:meth:`PairResult.to_dict`);
    ``acceptance`` the best one's sequence_score, ratio, consistency and the thresholds
    (accept_score, accept_ratio, agree_k, agree_m, accept_distance); ``accepted`` the decision
    on the best candidate; ``verification`` the block of :func:`verification_info`;
    ``closure`` the loop-closure decision (:func:`closure_block`, with ``entry_stamp``).
    """
    ranked = []
    for rank, cand in enumerate(candidates, start=1):
        distance = cand.get('distance')
        ranked.append({'rank': rank, 'entry': int(cand['entry']),
                       'stamp_ns': int(cand['stamp_ns']),
                       'distance': None if distance is None else float(distance),
                       'sequence_score': float(cand['sequence_score']),
                       'speed': float(cand['speed']),
                       'accepted': bool(accepted) and rank == 1, 'origin': cand['origin'],
                       'pose': pose_dict(cand.get('pose')),
                       **{k: str(cand[k]) for k in ('robot', 'session') if k in cand},
                       'verification': dict(cand.get('verification') or NOT_VERIFIED)})
    info = dict(verification or verification_info())
    info['verified'] = bool(ranked) and ranked[0]['verification']['verified']
    return {
        'schema': SCHEMA_NAME, 'schema_version': SCHEMA_VERSION,
        'header': {'stamp': stamp_dict(stamp_ns), 'stamp_ns': int(stamp_ns),
                   'frame_id': str(frame_id)},
        'window': {'length': len(window_stamps), 'stamps_ns': [int(s) for s in window_stamps]},
        'map': {key: map_info[key] for key in ('id', 'version', 'size', 'searched', 'frame_id')},
        'method': str(method), 'metric': 'l2',
        'matching': {'normalisation': str(matching['normalisation']),
                     'sequence_length': int(matching['sequence_length']),
                     'depth': int(matching['depth']),
                     'speed_min': float(matching['speed_min']),
                     'speed_max': float(matching['speed_max'])},
        'acceptance': {'sequence_score': float(acceptance['sequence_score']),
                       'ratio': float(acceptance['ratio']),
                       'consistency': int(acceptance['consistency']),
                       'accept_score': float(acceptance['accept_score']),
                       'accept_ratio': float(acceptance['accept_ratio']),
                       'agree_k': int(acceptance['agree_k']),
                       'agree_m': int(acceptance['agree_m']),
                       'accept_distance': float(acceptance['accept_distance'])},
        'accept_distance': float(acceptance['accept_distance']),
        'accepted': bool(ranked) and bool(accepted),
        'candidates': ranked,
        'verification': info,
        'loop_closure': closure_block(closure, ranked, stamp_ns, entry_stamp),
        'latency_ms': {k: round(float(v), 3) for k, v in latency_ms.items()},
    }


def document_of(out: WindowOutput, entry_stamp: EntryStamp | None = None) -> dict:
    """Return the document of one window the live runner produced (node and in-order replays)."""
    result = out.result
    return make_document(
        stamp_ns=result.stamp_ns, frame_id=out.frame.frame_id,
        window_stamps=result.window_stamps, map_info=out.map_info, method=out.method,
        matching=out.matching._asdict(), acceptance=out.acceptance._asdict(),
        accepted=result.accepted, candidates=result.candidates,
        latency_ms={k: v * 1e3 for k, v in out.latency_s.items()},
        verification=verification_info(*out.verification), closure=result.closure,
        entry_stamp=entry_stamp)


def dumps(doc: dict) -> str:
    """Serialise a document compactly (what goes into ``std_msgs/String.data``)."""
    return json.dumps(doc, separators=(',', ':'), allow_nan=False)


_TYPES = {'integer': int, 'number': (int, float), 'string': str, 'boolean': bool,
          'object': dict, 'array': list, 'null': type(None)}


def _type_ok(value: Any, names: str | list) -> bool:
    for name in [names] if isinstance(names, str) else names:
        if name in ('integer', 'number') and isinstance(value, bool):
            continue
        if isinstance(value, _TYPES[name]):
            return name != 'number' or math.isfinite(value)
    return False


def _check(value: Any, schema: dict, where: str) -> None:
    if 'const' in schema and value != schema['const']:
        raise ValueError(f'{where}: expected {schema["const"]!r}, got {value!r}')
    if 'enum' in schema and value not in schema['enum']:
        raise ValueError(f'{where}: expected one of {schema["enum"]}, got {value!r}')
    if 'type' in schema and not _type_ok(value, schema['type']):
        raise ValueError(f'{where}: expected {schema["type"]}, got {value!r}')
    if 'minimum' in schema and value is not None and value < schema['minimum']:
        raise ValueError(f'{where}: expected >= {schema["minimum"]}, got {value!r}')
    if isinstance(value, dict):
        missing = [key for key in schema.get('required', []) if key not in value]
        if missing:
            raise ValueError(f'{where}: missing key(s) {missing}')
        for key, sub in schema.get('properties', {}).items():
            if key in value:
                _check(value[key], sub, f'{where}.{key}')
        extra = schema.get('additionalProperties')
        if extra is not None:
            for key, item in value.items():
                _check(item, extra, f'{where}.{key}')
    if isinstance(value, list) and 'items' in schema:
        for i, item in enumerate(value):
            _check(item, schema['items'], f'{where}[{i}]')


def validate(doc: Any) -> dict:
    """Check a parsed document against :data:`JSON_SCHEMA`; raise ValueError naming the field."""
    if isinstance(doc, dict) and doc.get('schema_version') != SCHEMA_VERSION:
        raise ValueError(f'schema_version {doc.get("schema_version")!r} is not supported; this '
                         f'reader understands version {SCHEMA_VERSION}')
    _check(doc, JSON_SCHEMA, 'candidates')
    ranks = [c['rank'] for c in doc['candidates']]
    if ranks != list(range(1, len(ranks) + 1)):
        raise ValueError(f'candidates: ranks {ranks} are not 1, 2, ...')
    scores = [c['sequence_score'] for c in doc['candidates']]
    if not doc['verification']['reranked'] and scores != sorted(scores):
        raise ValueError(f'candidates: sequence scores {scores} are not ascending')
    flagged = [c['rank'] for c in doc['candidates'] if c['accepted']]
    if flagged not in ([], [1]) or bool(flagged) != doc['accepted']:
        raise ValueError(f'candidates: accepted flags on ranks {flagged} disagree with '
                         f'accepted={doc["accepted"]!r} (only the best can be accepted)')
    return doc


def parse(text: str) -> dict:
    """Parse and validate the ``data`` of one ``~/candidates`` message."""
    try:
        doc = json.loads(text)
    except ValueError as err:
        raise ValueError(f'candidates message is not JSON: {err}') from err
    return validate(doc)
