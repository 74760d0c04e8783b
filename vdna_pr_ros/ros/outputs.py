"""
The node's per-window publishers: ``~/candidates``, ``~/loop_closures``, ``~/markers``.

One candidates document per window (:func:`candidates.document_of`) is converted into
``vdna_pr_msgs/PlaceCandidates`` (every full window) and ``vdna_pr_msgs/LoopClosure`` (windows
whose decision is a loop closure), and, with the deprecated ``node.publish_json``, published
as JSON on ``~/candidates_json``. Map look-ups (the stamp and pose of a verifying pair's map
entry, the entry positions of the markers) read rows of the live map without the runner's
lock: entries are only ever appended, and a row once written never changes.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from vdna_pr_ros.pipeline.run_records import WindowOutput
from vdna_pr_ros.pipeline.runner import LiveRunner
from vdna_pr_ros.ros import candidates as cand
from vdna_pr_ros.ros import markers, typed_messages
from vdna_pr_ros.ros.interfaces import LoopClosure, PlaceCandidates
from vdna_pr_ros.ros.messages import time_to_ns

#: Seconds between republications of the map entries' marker while the map grows.
ENTRY_MARKER_PERIOD_S = 1.0


class WindowPublishers:
    """Create the typed publishers on ``node`` and publish each window the runner emits."""

    def __init__(self, node: Any, runner: LiveRunner) -> None:
        """Create the publishers (``~/candidates_json`` only while it is in use)."""
        self.runner = runner
        self.candidates = node.create_publisher(PlaceCandidates, '~/candidates', 10)
        self.closures = node.create_publisher(LoopClosure, '~/loop_closures', 10)
        self.markers = node.create_publisher(MarkerArray, '~/markers', 10)
        self.json = node.create_publisher(String, '~/candidates_json', 10)
        self.closure_count = 0
        # the runner's threads (backbone, verifier) may both publish: marker state is shared
        self._lock = threading.Lock()
        self._marked_version: Any = None
        self._marked_at = 0.0

    def _rows(self) -> Any:
        return self.runner.pipeline.map.db

    def entry_stamp(self, entry: int) -> int | None:
        """Return the stamp of map entry ``entry``'s newest frame (None: no such entry)."""
        db = self._rows()
        if db is None or not 0 <= entry < len(db):
            return None
        return int(db.stamps_ns[entry, -1])

    def entry_pose(self, entry: int) -> np.ndarray | None:
        """Return map entry ``entry``'s pose (None: unknown)."""
        db = self._rows()
        if db is None or not 0 <= entry < len(db):
            return None
        return db.poses[entry]

    def publish(self, out: WindowOutput, publish_json: bool) -> dict:
        """Publish one window; return its candidates document."""
        doc = cand.document_of(out, self.entry_stamp)
        self.candidates.publish(typed_messages.candidates_msg(doc))
        if publish_json:
            self.json.publish(String(data=cand.dumps(doc)))
        closure = typed_messages.loop_closure_msg(doc, self.entry_pose)
        if closure is not None:
            self.closures.publish(closure)
        with self._lock:
            self._publish_markers(doc, closure)
        return doc

    def _publish_markers(self, doc: dict, closure: LoopClosure | None) -> None:
        stamp_ns, frame = doc['header']['stamp_ns'], doc['map']['frame_id']
        found = []
        now = time.monotonic()
        version = (doc['map']['id'], doc['map']['version'])
        if version != self._marked_version and now - self._marked_at >= ENTRY_MARKER_PERIOD_S:
            db = self._rows()
            if db is not None and db.has_poses:
                found.append(markers.entry_marker(db.poses[db.pose_known, :3], stamp_ns, frame))
            self._marked_version, self._marked_at = version, now
        if closure is not None and closure.has_map_pose:
            query = self.runner.poses.at(time_to_ns(closure.query_stamp))
            p = closure.map_pose.position
            found += markers.closure_markers(
                self.closure_count, stamp_ns, frame, (p.x, p.y, p.z),
                None if query is None else query[:3])
            self.closure_count += 1
        if found:
            self.markers.publish(markers.marker_array(found))
