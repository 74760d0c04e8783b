# noqa: A005 (the package layout names this subpackage io)
"""
Image and bag input shared by the ROS node and the offline tools (no rclpy needed).

:mod:`.images` decodes message fields and files to HxWx3 uint8 RGB, :mod:`.sources` iterates
frames of bags and image folders, :mod:`.poses` reads pose tracks, :mod:`.bag_writer` writes
test/demo bags.
"""

from vdna_pr_ros.io.bag_writer import write_image_bag
from vdna_pr_ros.io.images import (
    decode_compressed,
    decode_message,
    decode_raw,
    encode_compressed,
    encode_raw,
    MAX_PIXELS,
    read_image_file,
    SUPPORTED_ENCODINGS,
)
from vdna_pr_ros.io.poses import list_pose_topics, PoseTrack, read_bag_poses, read_pose_csv
from vdna_pr_ros.io.sources import (
    Frame,
    FrameSource,
    list_image_topics,
    open_source,
    Selection,
    SourceStats,
)

__all__ = [
    'Frame',
    'FrameSource',
    'MAX_PIXELS',
    'PoseTrack',
    'SUPPORTED_ENCODINGS',
    'Selection',
    'SourceStats',
    'decode_compressed',
    'decode_message',
    'decode_raw',
    'encode_compressed',
    'encode_raw',
    'list_image_topics',
    'list_pose_topics',
    'open_source',
    'read_bag_poses',
    'read_image_file',
    'read_pose_csv',
    'write_image_bag',
]
