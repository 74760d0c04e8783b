"""
The node's typed answer: a candidates document as ``vdna_pr_msgs`` messages, and back.

The node assembles one document per window (:mod:`vdna_pr_ros.ros.candidates`, the one place
its numbers are put together) and converts it here, so ``~/candidates``
(``PlaceCandidates``), ``~/loop_closures`` (``LoopClosure``) and the deprecated JSON carry the
same data. :func:`document_from` turns a ``PlaceCandidates`` back into the document the
replays score (:mod:`vdna_pr_ros.evaluation.live`). Unknown numbers travel as NaN, unknown
entries as ``Verification.NO_ENTRY`` and unknown poses and stamps with a false ``has_*`` flag
(each field is documented in its .msg file under ``vdna_pr_msgs/msg``).
"""

from __future__ import annotations

import math
from typing import Any, Callable

from geometry_msgs.msg import Pose, PoseWithCovariance, Quaternion, Vector3

from vdna_pr_ros.matching.decision import LoopDecision
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros.interfaces import (
    Acceptance, LoopClosure, MatchingSummary, PlaceCandidate, PlaceCandidates, Verification,
    VerificationSettings)
from vdna_pr_ros.ros.messages import header, ns_to_time, time_to_ns

NAN = float('nan')
#: Looks up the pose ``[x, y, z, qx, qy, qz, qw]`` of a map entry (None: unknown).
EntryPose = Callable[[int], Any]


def _number(value: float | None) -> float:
    return NAN if value is None else float(value)


def _optional(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _xyz(msg: Any) -> dict:
    return {'x': msg.x, 'y': msg.y, 'z': msg.z}


def _pose_msg(pose: dict | None) -> tuple[bool, Pose]:
    msg = Pose()
    if pose is None:
        return False, msg
    msg.position.x, msg.position.y, msg.position.z = (float(pose['position'][k]) for k in 'xyz')
    q = pose['orientation']
    msg.orientation = Quaternion(x=float(q['x']), y=float(q['y']), z=float(q['z']),
                                 w=float(q['w']))
    return True, msg


def _pose_dict(msg: Pose) -> dict:
    return {'position': _xyz(msg.position),
            'orientation': {**_xyz(msg.orientation), 'w': msg.orientation.w}}


def verification_msg(check: dict) -> Verification:
    """Convert a candidate's ``verification`` dict into a ``Verification``."""
    msg = Verification(status=check['status'], verified=bool(check['verified']),
                       matches=int(check['matches']), inliers=int(check['inliers']),
                       inlier_ratio=float(check['inlier_ratio']), model=check['model'] or '',
                       frame_offset=int(check['frame_offset']),
                       verifier=check.get('verifier', ''))
    pose = check['relative_pose']
    msg.has_relative_pose = pose is not None
    if pose is not None:
        r, t = pose['rotation'], pose['translation_direction']
        msg.rotation = Quaternion(**{k: float(r[k]) for k in 'xyzw'})
        msg.translation_direction = Vector3(**{k: float(t[k]) for k in 'xyz'})
    msg.has_query_stamp = check['query_stamp_ns'] is not None
    if msg.has_query_stamp:
        msg.query_stamp = ns_to_time(check['query_stamp_ns'])
    msg.map_entry = Verification.NO_ENTRY if check['map_entry'] is None \
        else int(check['map_entry'])
    return msg


def verification_dict(msg: Verification) -> dict:
    """Convert a ``Verification`` back into the document's dict."""
    pose = None
    if msg.has_relative_pose:
        pose = {'rotation': {**_xyz(msg.rotation), 'w': msg.rotation.w},
                'translation_direction': _xyz(msg.translation_direction), 'scale': 'unknown'}
    return {'status': msg.status, 'verified': msg.verified, 'matches': msg.matches,
            'inliers': msg.inliers, 'inlier_ratio': msg.inlier_ratio,
            'model': msg.model or None, 'relative_pose': pose, 'frame_offset': msg.frame_offset,
            'map_entry': None if msg.map_entry == Verification.NO_ENTRY else msg.map_entry,
            'query_stamp_ns': time_to_ns(msg.query_stamp) if msg.has_query_stamp else None,
            'verifier': msg.verifier}


def _candidate_msg(c: dict) -> PlaceCandidate:
    has_pose, pose = _pose_msg(c['pose'])
    return PlaceCandidate(
        rank=c['rank'], entry=c['entry'], stamp=ns_to_time(c['stamp_ns']),
        distance=_number(c['distance']), sequence_score=c['sequence_score'], speed=c['speed'],
        accepted=c['accepted'], origin=c['origin'], robot=c.get('robot', ''),
        session=c.get('session', ''), has_pose=has_pose, pose=pose,
        verification=verification_msg(c['verification']))


def _candidate_dict(msg: PlaceCandidate) -> dict:
    store = {'robot': msg.robot, 'session': msg.session} \
        if msg.origin == PlaceCandidate.ORIGIN_STORE else {}
    return {'rank': msg.rank, 'entry': msg.entry, 'stamp_ns': time_to_ns(msg.stamp),
            'distance': _optional(msg.distance), 'sequence_score': msg.sequence_score,
            'speed': msg.speed, 'accepted': msg.accepted, 'origin': msg.origin,
            'pose': _pose_dict(msg.pose) if msg.has_pose else None, **store,
            'verification': verification_dict(msg.verification)}


def candidates_msg(doc: dict) -> PlaceCandidates:
    """Convert a candidates document (:func:`candidates.make_document`) to PlaceCandidates."""
    info, closure = doc['map'], doc['loop_closure']
    latency = doc['latency_ms']
    return PlaceCandidates(
        header=header(doc['header']['stamp_ns'], doc['header']['frame_id']),
        window_stamps=[ns_to_time(s) for s in doc['window']['stamps_ns']],
        map_id=info['id'], map_version=int(info['version']), map_size=info['size'],
        map_searched=info['searched'], map_frame_id=info['frame_id'], method=doc['method'],
        metric=doc['metric'], matching=MatchingSummary(**doc['matching']),
        acceptance=Acceptance(**doc['acceptance']), accepted=doc['accepted'],
        loop_closure=closure['loop_closure'], decided_by=closure['decided_by'],
        verifier=closure['verifier'], confidence=_number(closure['confidence']),
        candidates=[_candidate_msg(c) for c in doc['candidates']],
        verification=VerificationSettings(**doc['verification']),
        latency_stages=list(latency), latency_ms=[float(v) for v in latency.values()])


def _fields(msg: Any, names: list[str]) -> dict:
    return {name: getattr(msg, name) for name in names}


def document_from(msg: PlaceCandidates) -> dict:
    """
    Convert a PlaceCandidates back into its candidates document (what the replays score).

    The ``loop_closure`` block is rebuilt from the decision and the best candidate;
    ``map_stamp_ns`` is then null when an older verifying pair's map entry is not the best
    candidate (the stamp travels in the ``LoopClosure`` message).
    """
    ranked = [_candidate_dict(c) for c in msg.candidates]
    stamp_ns = time_to_ns(msg.header.stamp)
    decision = LoopDecision(msg.accepted, msg.loop_closure, msg.decided_by, msg.verifier,
                            msg.confidence)
    acceptance = _fields(msg.acceptance, list(cand.JSON_SCHEMA['properties']['acceptance']
                                              ['required']))
    return {
        'schema': cand.SCHEMA_NAME, 'schema_version': cand.SCHEMA_VERSION,
        'header': {'stamp': cand.stamp_dict(stamp_ns), 'stamp_ns': stamp_ns,
                   'frame_id': msg.header.frame_id},
        'window': {'length': len(msg.window_stamps),
                   'stamps_ns': [time_to_ns(s) for s in msg.window_stamps]},
        'map': {'id': msg.map_id, 'version': msg.map_version, 'size': msg.map_size,
                'searched': msg.map_searched, 'frame_id': msg.map_frame_id},
        'method': msg.method, 'metric': msg.metric,
        'matching': _fields(msg.matching, ['normalisation', 'sequence_length', 'depth',
                                           'speed_min', 'speed_max']),
        'acceptance': acceptance, 'accept_distance': acceptance['accept_distance'],
        'accepted': msg.accepted, 'candidates': ranked,
        'verification': _fields(msg.verification, ['enabled', 'features', 'min_inliers',
                                                   'reranked', 'verified', 'intrinsics']),
        'loop_closure': cand.closure_block(decision, ranked, stamp_ns),
        'latency_ms': dict(zip(msg.latency_stages, msg.latency_ms)),
    }


def _relative_pose(check: dict) -> PoseWithCovariance:
    """Return the verified relative pose with the covariance stated in ``LoopClosure.msg``."""
    pose = check['relative_pose']
    msg = PoseWithCovariance()
    t, r = pose['translation_direction'], pose['rotation']
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(t[k]) for k in 'xyz')
    msg.pose.orientation = Quaternion(**{k: float(r[k]) for k in 'xyzw'})
    diagonal = [LoopClosure.TRANSLATION_VARIANCE] * 3 + [LoopClosure.ROTATION_VARIANCE] * 3
    msg.covariance = [diagonal[i // 6] if i % 7 == 0 else 0.0 for i in range(36)]
    return msg


def loop_closure_msg(doc: dict, entry_pose: EntryPose | None = None) -> LoopClosure | None:
    """
    Return the ``LoopClosure`` of a document whose window is a loop closure, else None.

    ``entry_pose`` finds the pose of a verifying pair's map entry other than the best
    candidate's (whose pose the document carries).
    """
    block = doc['loop_closure']
    if not block['loop_closure']:
        return None
    best = doc['candidates'][0]
    check, entry = best['verification'], block['map_entry']
    msg = LoopClosure(
        header=header(doc['header']['stamp_ns'], doc['header']['frame_id']),
        map_id=doc['map']['id'], map_version=int(doc['map']['version']),
        map_frame_id=doc['map']['frame_id'], query_stamp=ns_to_time(block['query_stamp_ns']),
        map_entry=entry, map_stamp=ns_to_time(block['map_stamp_ns'] or 0),
        frame_offset=block['frame_offset'], candidate_entry=best['entry'],
        origin=block['origin'], confidence=_number(block['confidence']),
        decided_by=block['decided_by'], verifier=block['verifier'],
        sequence_score=best['sequence_score'], inliers=check['inliers'])
    pose = best['pose'] if entry == best['entry'] else cand.pose_dict(
        entry_pose(entry) if entry_pose is not None else None)
    msg.has_map_pose, msg.map_pose = _pose_msg(pose)
    # the relative pose relates the verifying pair only: not a fallback pair
    msg.has_relative_pose = check['relative_pose'] is not None \
        and check['map_entry'] == entry and check['query_stamp_ns'] == block['query_stamp_ns']
    if msg.has_relative_pose:
        msg.relative_pose = _relative_pose(check)
    return msg


def closure_dict(msg: LoopClosure) -> dict:
    """Return the two frames a LoopClosure joins and its evidence as plain values."""
    return {'stamp_ns': time_to_ns(msg.header.stamp), 'frame_id': msg.header.frame_id,
            'map_id': msg.map_id, 'map_version': msg.map_version,
            'map_frame_id': msg.map_frame_id, 'sequence_score': msg.sequence_score,
            'inliers': msg.inliers,
            'query_stamp_ns': time_to_ns(msg.query_stamp), 'map_entry': msg.map_entry,
            'map_stamp_ns': time_to_ns(msg.map_stamp), 'frame_offset': msg.frame_offset,
            'candidate_entry': msg.candidate_entry, 'origin': msg.origin,
            'decided_by': msg.decided_by, 'verifier': msg.verifier,
            'confidence': _optional(msg.confidence),
            'map_pose': _pose_dict(msg.map_pose) if msg.has_map_pose else None,
            'relative_pose': _pose_dict(msg.relative_pose.pose)
            if msg.has_relative_pose else None}
