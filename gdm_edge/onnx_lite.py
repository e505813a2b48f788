"""A numpy reference executor for gdm-edge's exported Q-network.

For boards where onnxruntime cannot be installed. It reads the ``.onnx``
file with a minimal protobuf decoder (no ``onnx`` package) and runs the graph
with numpy for the operators this network uses: Conv, Relu, Flatten, Gemm
(plus MatMul, Add and Reshape, which other exporters emit for the same
layers). Anything else is refused with the operator's name.

Protobuf wire format (https://protobuf.dev/programming-guides/encoding/):
each field is a varint key ``(number << 3) | wire_type``; wire type 0 is a
varint, 1 a fixed 64-bit, 2 a length-delimited blob, 5 a fixed 32-bit.
Field numbers are those of onnx/onnx.proto3.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gdm_edge.errors import InputFileError

SUPPORTED_OPS = ("Conv", "Relu", "Flatten", "Gemm", "MatMul", "Add", "Reshape")
_DTYPES = {1: np.float32, 2: np.uint8, 3: np.int8, 6: np.int32, 7: np.int64, 11: np.float64}


class _DecodeError(ValueError):
    pass


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        if pos >= len(buf):
            raise _DecodeError("truncated varint")
        b = buf[pos]
        pos += 1
        out |= (b & 0x7F) << shift
        if not b & 0x80:
            return out, pos
        shift += 7
        if shift > 70:
            raise _DecodeError("varint too long")


def _fields(buf: bytes) -> list[tuple[int, int, object]]:
    """Decode one message level into (field number, wire type, value)."""
    out, pos = [], 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, pos = _varint(buf, pos)
        elif wt == 1:
            v, pos = buf[pos : pos + 8], pos + 8
        elif wt == 2:
            n, pos = _varint(buf, pos)
            if pos + n > len(buf):
                raise _DecodeError("truncated field")
            v, pos = buf[pos : pos + n], pos + n
        elif wt == 5:
            v, pos = buf[pos : pos + 4], pos + 4
        else:
            raise _DecodeError(f"wire type {wt}")
        if pos > len(buf):
            raise _DecodeError("truncated field")
        out.append((num, wt, v))
    return out


def _str(b: object) -> str:
    return bytes(b).decode("utf-8")  # type: ignore[arg-type]


def _packed_varints(v: object, wt: int) -> list[int]:
    if wt == 0:
        return [int(v)]  # type: ignore[arg-type]
    vals, pos, b = [], 0, bytes(v)  # type: ignore[arg-type]
    while pos < len(b):
        x, pos = _varint(b, pos)
        vals.append(x)
    return vals


def _signed(x: int) -> int:
    return x - (1 << 64) if x >= 1 << 63 else x


def _tensor(buf: bytes) -> tuple[str, np.ndarray]:
    dims: list[int] = []
    dtype, name, raw = 1, "", None
    floats: list[float] = []
    int64s: list[int] = []
    for num, wt, v in _fields(buf):
        if num == 1:
            dims += [_signed(x) for x in _packed_varints(v, wt)]
        elif num == 2:
            dtype = int(v)  # type: ignore[arg-type]
        elif num == 4:
            b = bytes(v)  # type: ignore[arg-type]
            floats += list(struct.unpack(f"<{len(b) // 4}f", b)) if wt == 2 else [struct.unpack("<f", b)[0]]
        elif num in (5, 7):  # int32_data (also int8/uint8/int16 values), int64_data
            int64s += [_signed(x) for x in _packed_varints(v, wt)]
        elif num == 8:
            name = _str(v)
        elif num == 9:
            raw = bytes(v)  # type: ignore[arg-type]
    if dtype not in _DTYPES:
        raise _DecodeError(f"tensor {name!r} has unsupported data type {dtype}")
    dt = _DTYPES[dtype]
    if raw is not None:
        arr = np.frombuffer(raw, dtype=np.dtype(dt).newbyteorder("<")).astype(dt)
    elif floats:
        arr = np.array(floats, dtype=dt)
    else:
        arr = np.array(int64s, dtype=dt)
    return name, arr.reshape(dims) if dims else arr.reshape(())


@dataclass
class _Node:
    op: str
    inputs: list[str]
    outputs: list[str]
    attrs: dict[str, object] = field(default_factory=dict)
    domain: str = ""


def _attribute(buf: bytes) -> tuple[str, object]:
    name, f, i, ints, floats, text = "", None, None, [], [], None
    for num, wt, v in _fields(buf):
        if num == 1:
            name = _str(v)
        elif num == 4:
            text = _str(v)
        elif num == 2:
            f = struct.unpack("<f", bytes(v))[0]  # type: ignore[arg-type]
        elif num == 3:
            i = _signed(int(v))  # type: ignore[arg-type]
        elif num == 7:
            b = bytes(v)  # type: ignore[arg-type]
            floats += list(struct.unpack(f"<{len(b) // 4}f", b)) if wt == 2 else [struct.unpack("<f", b)[0]]
        elif num == 8:
            ints += [_signed(x) for x in _packed_varints(v, wt)]
    if ints:
        return name, ints
    if floats:
        return name, floats
    if text is not None:
        return name, text
    return name, f if f is not None else i


def _value_info(buf: bytes) -> tuple[str, int | None, list[int | str]]:
    """(name, element type, shape with dim_param strings) of a ValueInfoProto."""
    name, elem, shape = "", None, []
    for num, _, v in _fields(buf):
        if num == 1:
            name = _str(v)
        elif num == 2:  # TypeProto
            for n2, _, v2 in _fields(bytes(v)):  # type: ignore[arg-type]
                if n2 == 1:  # tensor_type
                    for n3, _, v3 in _fields(bytes(v2)):  # type: ignore[arg-type]
                        if n3 == 1:
                            elem = int(v3)  # type: ignore[arg-type]
                        elif n3 == 2:  # shape
                            for n4, _, v4 in _fields(bytes(v3)):  # type: ignore[arg-type]
                                if n4 == 1:
                                    dim: int | str = "?"
                                    for n5, _, v5 in _fields(bytes(v4)):  # type: ignore[arg-type]
                                        dim = int(v5) if n5 == 1 else _str(v5)  # type: ignore[arg-type]
                                    shape.append(dim)
    return name, elem, shape


@dataclass
class OnnxGraph:
    nodes: list[_Node]
    initializers: dict[str, np.ndarray]
    inputs: list[tuple[str, int | None, list[int | str]]]
    outputs: list[str]
    metadata: dict[str, str]


def content_digest(data: bytes, skip_metadata_key: str) -> str:
    """sha256 of an ONNX file's every top-level field (graph, opsets, producer, metadata) but the
    ``metadata_props`` entry under ``skip_metadata_key``: what a record stored in that entry can vouch
    for. InputFileError-free: a file that does not decode gives the digest of its raw bytes."""
    h = hashlib.sha256()
    try:
        fields = _fields(data)
    except _DecodeError:
        return hashlib.sha256(data).hexdigest()
    for num, wt, v in fields:
        if num == 14 and wt == 2:
            try:
                key = dict((n, x) for n, _, x in _fields(bytes(v))).get(1, b"")  # type: ignore[arg-type]
            except _DecodeError:
                key = b""
            if bytes(key) == skip_metadata_key.encode():  # type: ignore[arg-type]
                continue
        b = bytes(v) if isinstance(v, (bytes, bytearray, memoryview)) else str(v).encode()
        h.update(b"%d:%d:%d:" % (num, wt, len(b)))
        h.update(b)
    return h.hexdigest()


def read_onnx(path: str | Path, data: bytes | None = None) -> OnnxGraph:
    """Parse an ONNX file (or ``data``, its bytes already read); InputFileError when it is not a readable
    ONNX model."""
    p = Path(path)
    if data is None:
        if not p.is_file():
            raise InputFileError(p, "file not found")
        data = p.read_bytes()
    try:
        meta: dict[str, str] = {}
        graph = None
        for num, wt, v in _fields(data):
            if num == 7 and wt == 2:
                graph = bytes(v)  # type: ignore[arg-type]
            elif num == 14 and wt == 2:
                kv = {n: _str(x) for n, _, x in _fields(bytes(v))}  # type: ignore[arg-type]
                meta[kv.get(1, "")] = kv.get(2, "")
        if graph is None:
            raise _DecodeError("no graph")
        nodes, inits, inputs, outputs = [], {}, [], []
        for num, _, v in _fields(graph):
            b = bytes(v)  # type: ignore[arg-type]
            if num == 1:
                node = _Node("", [], [])
                for n2, _, v2 in _fields(b):
                    if n2 == 1:
                        node.inputs.append(_str(v2))
                    elif n2 == 2:
                        node.outputs.append(_str(v2))
                    elif n2 == 4:
                        node.op = _str(v2)
                    elif n2 == 7:
                        node.domain = _str(v2)
                    elif n2 == 5:
                        k, val = _attribute(bytes(v2))  # type: ignore[arg-type]
                        node.attrs[k] = val
                nodes.append(node)
            elif num == 5:
                name, arr = _tensor(b)
                inits[name] = arr
            elif num == 11:
                inputs.append(_value_info(b))
            elif num == 12:
                outputs.append(_value_info(b)[0])
    except (_DecodeError, UnicodeDecodeError, struct.error, ValueError) as e:
        raise InputFileError(p, f"not a readable ONNX model ({e})") from e
    inputs = [i for i in inputs if i[0] not in inits]
    if not nodes or not inputs or not outputs:
        raise InputFileError(p, "not a readable ONNX model (empty graph)")
    return OnnxGraph(nodes, inits, inputs, outputs, meta)


def _conv2d(x: np.ndarray, w: np.ndarray, b: np.ndarray | None, pads, strides, dilations, group) -> np.ndarray:
    if group != 1 or any(d != 1 for d in dilations):
        raise NotImplementedError("Conv with groups or dilation")
    n, c, h, wd = x.shape
    oc, _, kh, kw = w.shape
    pt, pl, pb, pr = pads
    xp = np.pad(x, ((0, 0), (0, 0), (pt, pb), (pl, pr)))
    sh, sw = strides
    oh = (h + pt + pb - kh) // sh + 1
    ow = (wd + pl + pr - kw) // sw + 1
    # im2col through a strided view: [n, c, kh, kw, oh, ow]
    s = xp.strides
    cols = np.lib.stride_tricks.as_strided(
        xp, (n, c, kh, kw, oh, ow), (s[0], s[1], s[2], s[3], s[2] * sh, s[3] * sw), writeable=False
    )
    out = np.tensordot(w, cols, axes=([1, 2, 3], [1, 2, 3]))  # [oc, n, oh, ow]
    out = out.transpose(1, 0, 2, 3)
    if b is not None:
        out = out + b.reshape(1, oc, 1, 1)
    return np.ascontiguousarray(out, dtype=x.dtype)


class NumpyExecutor:
    """Runs an ``OnnxGraph`` of supported operators with numpy (float32)."""

    def __init__(self, graph: OnnxGraph):
        bad = sorted({n.op if n.domain in ("", "ai.onnx") else f"{n.domain}.{n.op}" for n in graph.nodes}
                     - set(SUPPORTED_OPS))
        if bad:
            quantised = any("Integer" in op or "Quantize" in op for op in bad)
            raise NotImplementedError(f"numpy executor does not support operator(s) {', '.join(bad)}"
                                      + ("; an int8 model needs onnxruntime" if quantised else ""))
        # A damaged or foreign graph is refused here, by name, rather than as a KeyError at the first
        # decision: every input defined before it is used, the output produced, no attribute this
        # executor would silently ignore.
        known = set(graph.initializers) | {graph.inputs[0][0]}
        for n in graph.nodes:
            missing = [i for i in n.inputs if i and i not in known]
            if missing:
                raise NotImplementedError(f"{n.op} node reads {missing[0]!r}, which no earlier node or initializer "
                                          "defines")
            if n.attrs.get("auto_pad", "NOTSET") != "NOTSET":
                raise NotImplementedError(f"{n.op} with auto_pad {n.attrs['auto_pad']}")
            if not n.outputs:
                raise NotImplementedError(f"{n.op} node with no output")
            known.update(n.outputs)
        if graph.outputs[0] not in known:
            raise NotImplementedError(f"graph output {graph.outputs[0]!r} is computed by no node")
        self.graph = graph
        self.input_name = graph.inputs[0][0]

    def run(self, x: np.ndarray) -> np.ndarray:
        env: dict[str, np.ndarray] = dict(self.graph.initializers)
        env[self.input_name] = x
        for node in self.graph.nodes:
            ins = [env[i] if i else None for i in node.inputs]
            a = node.attrs
            if node.op == "Conv":
                w = ins[1]
                k = len(w.shape) - 2
                y = _conv2d(ins[0], w, ins[2] if len(ins) > 2 else None, a.get("pads", [0] * 2 * k),
                            a.get("strides", [1] * k), a.get("dilations", [1] * k), a.get("group", 1))
            elif node.op == "Relu":
                y = np.maximum(ins[0], 0)
            elif node.op == "Flatten":
                axis = int(a.get("axis", 1))
                y = ins[0].reshape(int(np.prod(ins[0].shape[:axis])), -1)
            elif node.op == "Reshape":
                shape = [ins[0].shape[i] if s == 0 else s for i, s in enumerate(ins[1].tolist())]
                y = ins[0].reshape(shape)
            elif node.op == "Gemm":
                A, B = ins[0], ins[1]
                if a.get("transA", 0):
                    A = A.T
                if a.get("transB", 0):
                    B = B.T
                y = float(a.get("alpha", 1.0)) * (A @ B)
                if len(ins) > 2 and ins[2] is not None:
                    y = y + float(a.get("beta", 1.0)) * ins[2]
            elif node.op == "MatMul":
                y = ins[0] @ ins[1]
            else:  # Add
                y = ins[0] + ins[1]
            env[node.outputs[0]] = np.asarray(y, dtype=np.float32)
        return env[self.graph.outputs[0]]
