"""Checks a log's ``/scan`` channel against Foxglove's published protobuf LaserScan.

The messages are decoded with the descriptor the file itself carries (what Foxglove reads),
and that descriptor must be the one ``foxglove-schemas-protobuf`` publishes.
"""

from __future__ import annotations

import math
from pathlib import Path

from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from google.protobuf import descriptor_pb2, message_factory

from common.data.dataset import TOPIC_SCAN, TOPIC_SCAN_RAW, decode_scan_raw
from common.data.mcaplog import McapLog

_FIELD_TYPES = {  # what Foxglove's LaserScan.proto declares, by field name
    "timestamp": ("TYPE_MESSAGE", ".google.protobuf.Timestamp"),
    "frame_id": ("TYPE_STRING", ""),
    "pose": ("TYPE_MESSAGE", ".foxglove.Pose"),
    "start_angle": ("TYPE_DOUBLE", ""),
    "end_angle": ("TYPE_DOUBLE", ""),
    "ranges": ("TYPE_DOUBLE", ""),
    "intensities": ("TYPE_DOUBLE", ""),
}


def published_file() -> descriptor_pb2.FileDescriptorProto:
    proto = descriptor_pb2.FileDescriptorProto()
    LaserScan.DESCRIPTOR.file.CopyToProto(proto)
    return proto


def check_scan_channel(path: Path) -> int:
    """Assert every /scan message of ``path`` is a valid foxglove.LaserScan; how many."""
    with McapLog(path) as log:
        (channel,) = [c for c in log.channels() if c.topic == TOPIC_SCAN]
        assert channel.message_encoding == "protobuf"
        assert channel.schema is not None and channel.schema.name == "foxglove.LaserScan"
        assert channel.schema.encoding == "protobuf"
        files = descriptor_pb2.FileDescriptorSet.FromString(channel.schema.data)
        by_name = {f.name: f for f in files.file}
        assert by_name["foxglove/LaserScan.proto"] == published_file()
        (message_type,) = [m for m in by_name["foxglove/LaserScan.proto"].message_type]
        declared = {
            f.name: (descriptor_pb2.FieldDescriptorProto.Type.Name(f.type), f.type_name)
            for f in message_type.field
        }
        assert declared == _FIELD_TYPES
        cls = message_factory.GetMessages(list(files.file))["foxglove.LaserScan"]
        raw = {m.log_time_ns: m.data for m in log.messages([TOPIC_SCAN_RAW])}
        count = 0
        for message in log.messages([TOPIC_SCAN]):
            view = cls.FromString(message.data)
            assert view.HasField("timestamp") and view.HasField("pose")
            assert view.timestamp.ToNanoseconds() == message.log_time_ns
            assert view.pose.orientation.w == 1.0 and view.frame_id
            scan = decode_scan_raw(raw[message.log_time_ns], view.frame_id)
            assert len(view.ranges) == len(scan.ranges) and len(view.intensities) == 0
            assert math.isclose(view.start_angle, scan.angle_min)
            assert math.isclose(view.end_angle, float(scan.angles()[-1]))
            valid = scan.valid()
            for shown, ok, r in zip(view.ranges, valid, scan.ranges, strict=True):
                assert (math.isnan(shown) and not ok) or abs(shown - float(r)) < 5e-4
            count += 1
        return count
