"""Protobuf messages of our own for MCAP channels without a Foxglove well-known schema.

`tensor.proto` is the definition a person (or another language) reads; the Python class is built at runtime
from the same fields so that no generated code has to match the installed protobuf runtime.
"""
from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PROTO_PACKAGE = "drivekit"
TENSOR_PROTO_FILE = "drivekit/tensor.proto"

_F = descriptor_pb2.FieldDescriptorProto
# (name, number, type, label) exactly as in tensor.proto
TENSOR_FIELDS = (
    ("name", 1, _F.TYPE_STRING, _F.LABEL_OPTIONAL),
    ("dtype", 2, _F.TYPE_STRING, _F.LABEL_OPTIONAL),
    ("shape", 3, _F.TYPE_UINT32, _F.LABEL_REPEATED),
    ("data", 4, _F.TYPE_BYTES, _F.LABEL_OPTIONAL),
)


def _build_tensor_class():
    file_proto = descriptor_pb2.FileDescriptorProto(name=TENSOR_PROTO_FILE, package=PROTO_PACKAGE, syntax="proto3")
    msg = file_proto.message_type.add(name="Tensor")
    for name, number, type_, label in TENSOR_FIELDS:
        msg.field.add(name=name, number=number, type=type_, label=label)
    # a private pool: the default one may already hold an unrelated "drivekit/tensor.proto"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PROTO_PACKAGE}.Tensor"))


Tensor = _build_tensor_class()

__all__ = ["Tensor", "TENSOR_FIELDS", "TENSOR_PROTO_FILE"]
