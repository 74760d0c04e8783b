"""
Read what a bag recorded from the node's topics (``ros2 bag record /vpr_node/candidates ...``).

rosbags decodes the messages with the definitions read from ``vdna_pr_msgs``' own .msg files
(:func:`vdna_pr_ros.io.bagio.typestore`), and the documents come out as the live replays see
them (:func:`vdna_pr_ros.ros.typed_messages.document_from`).
"""

from __future__ import annotations

from pathlib import Path

from vdna_pr_ros.io import bagio
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import typed_messages

CANDIDATES_TYPE = 'vdna_pr_msgs/msg/PlaceCandidates'
LOOP_CLOSURE_TYPE = 'vdna_pr_msgs/msg/LoopClosure'


def read_candidates(path: str | Path, topic: str | None = None) -> list[dict]:
    """Return the candidates documents of ``topic`` (the only PlaceCandidates topic if None)."""
    with bagio.open_bag(path) as bag:
        topic, _ = bag.pick_topic(topic, (CANDIDATES_TYPE,), 'candidates')
        return [cand.validate(typed_messages.document_from(msg))
                for _, _, msg in bag.messages(topic)]


def read_loop_closures(path: str | Path, topic: str | None = None) -> list[dict]:
    """Return the loop closures of ``topic`` (the only LoopClosure topic if None) as dicts."""
    with bagio.open_bag(path) as bag:
        topic, _ = bag.pick_topic(topic, (LOOP_CLOSURE_TYPE,), 'loop closure')
        return [typed_messages.closure_dict(msg) for _, _, msg in bag.messages(topic)]
