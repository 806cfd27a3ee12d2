"""Protobuf channels in MCAP: the schema record of a message class.

An MCAP ``protobuf`` schema is the ``FileDescriptorSet`` of the message's ``.proto`` file and
every file it imports, dependencies first, so a reader with no ``.proto`` files of its own
(Foxglove, ``mcap cat``) can decode the messages.
"""

from __future__ import annotations

from typing import Any

from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorProto, FileDescriptorSet

from common.data.mcaplog import SchemaSpec

PROTOBUF_ENCODING = "protobuf"


def file_descriptor_set(message_class: Any) -> bytes:
    """The serialized FileDescriptorSet of ``message_class``'s file and all it imports."""
    files = FileDescriptorSet()
    seen: set[str] = set()

    def add(file: FileDescriptor) -> None:
        if file.name in seen:
            return
        seen.add(file.name)
        for dependency in file.dependencies:
            add(dependency)
        proto = FileDescriptorProto()
        file.CopyToProto(proto)
        files.file.append(proto)

    add(message_class.DESCRIPTOR.file)
    return files.SerializeToString()


def protobuf_schema(message_class: Any) -> SchemaSpec:
    """The MCAP schema of a protobuf message class (named by its full name)."""
    return SchemaSpec(
        message_class.DESCRIPTOR.full_name, PROTOBUF_ENCODING, file_descriptor_set(message_class)
    )
