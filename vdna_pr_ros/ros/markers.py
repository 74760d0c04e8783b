"""
rviz markers of the node (``~/markers``, ``visualization_msgs/MarkerArray``).

Namespaces: ``map_entries`` (one sphere list of every map entry with a known pose, republished
when the map's revision changes), ``loop_closures`` (one line per loop closure, from the
query frame's odometry pose to the map entry's pose; ids count up so rviz keeps them all) and
``closure_entries`` (a sphere on the matched entry of each loop closure, also when the query's
pose is unknown). Every marker is in the map frame (``node.map_frame``), the frame the map's
poses and the node's odometry poses of online entries are in; the query camera frame is
never used, as its poses are not known in it.
"""

from __future__ import annotations

from typing import Sequence

from geometry_msgs.msg import Point
import numpy as np
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from vdna_pr_ros.ros.messages import header

ENTRY_COLOUR = ColorRGBA(r=0.2, g=0.6, b=1.0, a=0.8)
CLOSURE_COLOUR = ColorRGBA(r=1.0, g=0.3, b=0.1, a=1.0)


def _point(xyz: Sequence[float]) -> Point:
    return Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _marker(ns: str, marker_id: int, kind: int, stamp_ns: int, frame_id: str,
            scale: float, colour: ColorRGBA) -> Marker:
    marker = Marker(header=header(stamp_ns, frame_id), ns=ns, id=int(marker_id), type=kind,
                    action=Marker.ADD, color=colour)
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(scale)
    return marker


def entry_marker(positions: np.ndarray, stamp_ns: int, frame_id: str,
                 scale: float = 0.5) -> Marker:
    """Return the ``map_entries`` sphere list of the (n, 3) finite entry positions."""
    marker = _marker('map_entries', 0, Marker.SPHERE_LIST, stamp_ns, frame_id, scale,
                     ENTRY_COLOUR)
    marker.points = [_point(p) for p in np.asarray(positions, np.float64).reshape(-1, 3)]
    return marker


def closure_markers(index: int, stamp_ns: int, frame_id: str, map_xyz: Sequence[float],
                    query_xyz: Sequence[float] | None, scale: float = 0.2) -> list[Marker]:
    """
    Return the markers of loop closure number ``index``.

    A ``closure_entries`` sphere on the map entry, and a ``loop_closures`` line from the
    query's position to it when that position is known.
    """
    entry = _marker('closure_entries', index, Marker.SPHERE, stamp_ns, frame_id, 2 * scale,
                    CLOSURE_COLOUR)
    entry.pose.position = _point(map_xyz)
    markers = [entry]
    if query_xyz is not None:
        edge = _marker('loop_closures', index, Marker.LINE_LIST, stamp_ns, frame_id, scale,
                       CLOSURE_COLOUR)
        edge.points = [_point(query_xyz), _point(map_xyz)]
        markers.append(edge)
    return markers


def marker_array(markers: list[Marker]) -> MarkerArray:
    """Wrap markers in a ``MarkerArray``."""
    return MarkerArray(markers=list(markers))
