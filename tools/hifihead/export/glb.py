"""A small glTF 2.0 binary (GLB) writer: numpy arrays in, one ``.glb`` file out.

Only what a head needs: triangle meshes with POSITION/NORMAL/TANGENT/TEXCOORD_0, morph
targets (dense or sparse accessors), embedded PNG images, PBR materials, one
node per mesh in one scene. Every accessor gets its own tightly packed buffer view (no
byteStride needed), 4-byte aligned as the spec asks; POSITION accessors (morph targets
included) carry min/max as the spec requires.

Layout of a GLB (glTF 2.0 spec, "Binary glTF Layout"): a 12-byte header (magic ``glTF``,
version 2, total length), a JSON chunk padded with spaces and a BIN chunk padded with
zeros, each chunk 4-byte aligned.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# accessor componentType and bufferView target codes of the spec
_COMPONENT = {np.dtype(np.float32): 5126, np.dtype(np.uint32): 5125, np.dtype(np.uint16): 5123,
              np.dtype(np.uint8): 5121}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
TRIANGLES = 4


def _pad4(n: int) -> int:
    return (4 - n % 4) % 4


@dataclass
class GlbBuilder:
    """Collects glTF objects and binary data; :meth:`to_bytes` lays out the file."""

    generator: str = "hifihead"
    doc: dict[str, Any] = field(default_factory=dict)
    _chunks: list[bytes] = field(default_factory=list)
    _length: int = 0

    def _add(self, kind: str, obj: dict[str, Any]) -> int:
        items = self.doc.setdefault(kind, [])
        items.append(obj)
        return len(items) - 1

    def buffer_view(self, data: bytes, target: int | None = None) -> int:
        """A buffer view over ``data`` appended to the binary chunk (4-byte aligned)."""
        view = {"buffer": 0, "byteOffset": self._length, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self._chunks.append(data + b"\0" * _pad4(len(data)))
        self._length += len(data) + _pad4(len(data))
        return self._add("bufferViews", view)

    def accessor(self, array: np.ndarray, target: int | None = ARRAY_BUFFER, bounds: bool = False) -> int:
        """An accessor over ``array`` (n,) or (n, k) of float32/uint32/uint16/uint8; ``bounds``
        adds min/max (required for POSITION)."""
        a = np.ascontiguousarray(array)
        k = 1 if a.ndim == 1 else a.shape[1]
        acc: dict[str, Any] = {"bufferView": self.buffer_view(a.tobytes(), target),
                               "componentType": _COMPONENT[a.dtype], "count": len(a), "type": _TYPE[k]}
        if bounds:
            acc.update(_bounds(a.reshape(len(a), k)))
        return self._add("accessors", acc)

    def sparse_vec3(self, count: int, indices: np.ndarray, values: np.ndarray) -> int:
        """A float32 VEC3 accessor of ``count`` elements, zero except ``values`` (m, 3) at
        ``indices`` (m,) (strictly increasing), without a dense buffer view. With m = 0 it
        stores one explicit zero: the spec's buffer-less all-zero accessor is valid, but
        Assimp (Open3D, many DCC importers) cannot read it. Carries min/max (it is meant for
        morph-target POSITION)."""
        values = np.ascontiguousarray(values, np.float32).reshape(-1, 3)
        indices = np.asarray(indices).reshape(-1)
        if not len(values):
            indices, values = np.zeros(1, np.int64), np.zeros((1, 3), np.float32)
        idx = np.ascontiguousarray(indices, np.uint16 if count <= 65535 else np.uint32)
        lo, hi = values.min(axis=0), values.max(axis=0)
        if len(values) < count:                      # the implicit zeros count too
            lo, hi = np.minimum(lo, 0), np.maximum(hi, 0)
        acc = {"componentType": 5126, "count": int(count), "type": "VEC3",
               "sparse": {"count": len(values),
                          "indices": {"bufferView": self.buffer_view(idx.tobytes()), "componentType": _COMPONENT[idx.dtype]},
                          "values": {"bufferView": self.buffer_view(values.tobytes())}},
               "min": lo.tolist(), "max": hi.tolist()}
        return self._add("accessors", acc)

    def image_png(self, data: bytes, name: str) -> int:
        """An embedded PNG image and a texture sampling it (trilinear, repeat); returns the texture."""
        if "samplers" not in self.doc:
            self._add("samplers", {"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
        image = self._add("images", {"bufferView": self.buffer_view(data), "mimeType": "image/png", "name": name})
        return self._add("textures", {"sampler": 0, "source": image, "name": name})

    def material(self, obj: dict[str, Any]) -> int:
        return self._add("materials", obj)

    def mesh(self, name: str, primitives: list[dict[str, Any]], target_names: list[str] | None = None) -> int:
        """A mesh node in the scene; with morph targets, zero default weights and their names
        in ``extras.targetNames`` (the convention Blender and three.js read)."""
        mesh: dict[str, Any] = {"name": name, "primitives": primitives}
        if target_names:
            mesh["weights"] = [0.0] * len(target_names)
            mesh["extras"] = {"targetNames": list(target_names)}
        index = self._add("meshes", mesh)
        node = self._add("nodes", {"name": name, "mesh": index})
        if "scenes" not in self.doc:
            self.doc["scene"] = 0
            self._add("scenes", {"name": "head", "nodes": []})
        self.doc["scenes"][0]["nodes"].append(node)
        return index

    def to_bytes(self) -> bytes:
        doc = {"asset": {"version": "2.0", "generator": self.generator}, **self.doc}
        if self._length:
            doc["buffers"] = [{"byteLength": self._length}]
        js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
        js += b" " * _pad4(len(js))
        total = 12 + 8 + len(js) + (8 + self._length if self._length else 0)
        parts = [struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js]
        if self._length:
            parts.append(struct.pack("<I4s", self._length, b"BIN\0"))
            parts += self._chunks
        return b"".join(parts)


def _bounds(a: np.ndarray) -> dict[str, list]:
    lo, hi = a.min(axis=0), a.max(axis=0)
    cast = float if a.dtype.kind == "f" else int
    return {"min": [cast(x) for x in lo], "max": [cast(x) for x in hi]}


def read_glb(data: bytes) -> tuple[dict[str, Any], bytes]:
    """(JSON document, BIN chunk) of a GLB; ValueError when it is not one (for tests and tools)."""
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2 or length != len(data):
        raise ValueError("not a glTF 2.0 binary")
    n, kind = struct.unpack_from("<I4s", data, 12)
    if kind != b"JSON":
        raise ValueError("first chunk is not JSON")
    doc = json.loads(data[20:20 + n])
    rest = 20 + n
    binary = b""
    if rest < len(data):
        m, kind = struct.unpack_from("<I4s", data, rest)
        if kind != b"BIN\0":
            raise ValueError("second chunk is not BIN")
        binary = data[rest + 8:rest + 8 + m]
    return doc, binary


def read_accessor(doc: dict[str, Any], binary: bytes, index: int) -> np.ndarray:
    """The values of accessor ``index`` as a numpy array (sparse and bufferless ones resolved)."""
    acc = doc["accessors"][index]
    dtype = {v: k for k, v in _COMPONENT.items()}[acc["componentType"]]
    k = {v: k for k, v in _TYPE.items()}[acc["type"]]
    if "bufferView" in acc:
        view = doc["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        out = np.frombuffer(binary, dtype, acc["count"] * k, start).reshape(acc["count"], k).copy()
    else:
        out = np.zeros((acc["count"], k), dtype)
    if "sparse" in acc:
        sp = acc["sparse"]
        iv = doc["bufferViews"][sp["indices"]["bufferView"]]
        idx = np.frombuffer(binary, {v: k for k, v in _COMPONENT.items()}[sp["indices"]["componentType"]],
                            sp["count"], iv.get("byteOffset", 0))
        vv = doc["bufferViews"][sp["values"]["bufferView"]]
        out[idx] = np.frombuffer(binary, dtype, sp["count"] * k, vv.get("byteOffset", 0)).reshape(-1, k)
    return out[:, 0] if k == 1 else out
