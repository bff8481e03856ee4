"""A small ONNX -> torch interpreter for feed-forward CNNs (float32, autograd).

Loads an ONNX graph with the ``onnx`` package, folds every node whose inputs are all
constants (weights, ``DequantizeLinear`` of block-quantised int8 weights, ``Reshape`` of a
weight, ``Constant``) into float32 tensors once at load time, and runs the remaining nodes
with ``torch.nn.functional`` so gradients reach the graph input. ``load_cached`` keeps the
folded graph in a torch file keyed by the ONNX file's hash, so later processes skip
``import onnx`` and the folding (~1.1 s of ``import onnx`` alone here). Only the operators that
the supported recognition networks use are implemented; any other raises at load time.
``Conv`` followed by ``BatchNormalization`` (inference statistics, the conv output used
nowhere else) is fused into one convolution, which halves the per-layer work on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F


@dataclass
class _Node:
    op: str
    inputs: list[str]
    output: str
    attrs: dict = field(default_factory=dict)


def dequantize_linear(x: np.ndarray, scale: np.ndarray, zero_point: np.ndarray | None,
                      axis: int = 1, block_size: int = 0) -> np.ndarray:
    """ONNX ``DequantizeLinear`` (opset 21 semantics incl. blocked quantisation).

    x: integer tensor; scale/zero_point: scalar, per-axis (x.shape[axis],) or blocked (x's
    shape with dimension ``axis`` replaced by ceil(x.shape[axis] / block_size)).
    Returns float32 ``(x - zero_point) * scale`` with scale/zero_point broadcast.
    """
    xf = x.astype(np.float32)
    zp = np.zeros((), np.float32) if zero_point is None else zero_point.astype(np.float32)
    s = scale.astype(np.float32)
    if s.ndim == 0 or s.size == 1:
        return (xf - zp.reshape(())) * s.reshape(())
    axis = axis % x.ndim
    if block_size > 0:
        # blocked: each scale covers block_size consecutive elements along axis (last block may be short)
        n = x.shape[axis]
        nb = s.shape[axis]
        pad = nb * block_size - n
        xb = np.moveaxis(xf, axis, -1)
        if pad:
            xb = np.concatenate([xb, np.zeros(xb.shape[:-1] + (pad,), np.float32)], axis=-1)
        xb = xb.reshape(xb.shape[:-1] + (nb, block_size))
        sb = np.moveaxis(s, axis, -1)[..., None]
        zb = np.moveaxis(zp, axis, -1)[..., None] if zp.ndim else zp
        y = ((xb - zb) * sb).reshape(xb.shape[:-2] + (nb * block_size,))[..., :n]
        return np.ascontiguousarray(np.moveaxis(y, -1, axis))
    shape = [1] * x.ndim
    shape[axis] = -1
    return (xf - zp.reshape(shape) if zp.ndim else xf - zp) * s.reshape(shape)


class OnnxModule(torch.nn.Module):
    """A feed-forward ONNX graph (one input tensor, one output) as a torch module.

    ``forward(x)`` takes the graph's float input (e.g. (B, 3, 112, 112)) and returns its
    output tensor; batch size is free. Weights are frozen buffers (requires_grad False).
    """

    SUPPORTED = {"Conv", "BatchNormalization", "PRelu", "Sub", "Mul", "Add", "Dropout",
                 "Flatten", "Gemm", "Relu"}

    def __init__(self, path: str | Path, input_name: str | None = None, fuse_bn: bool = True):
        super().__init__()
        import onnx
        from onnx import numpy_helper

        model = onnx.load(str(path))
        g = model.graph
        consts: dict[str, np.ndarray] = {i.name: numpy_helper.to_array(i) for i in g.initializer}
        consumed = {i for n in g.node for i in n.input}
        # the quantiser leaves the float weights declared as (unused) graph inputs: skip them
        inputs = [i.name for i in g.input if i.name not in consts and i.name in consumed]
        if input_name is None:
            if len(inputs) != 1:
                raise ValueError(f"{path}: expected one non-constant graph input, got {inputs}")
            input_name = inputs[0]
        self.input_name = input_name
        self.output_name = g.output[0].name

        nodes: list[_Node] = []
        for n in g.node:
            attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
            if all(i == "" or i in consts for i in n.input):
                consts[n.output[0]] = self._fold(n.op_type, [consts.get(i) for i in n.input], attrs)
                continue
            if n.op_type not in self.SUPPORTED:
                raise ValueError(f"{path}: unsupported ONNX operator {n.op_type}")
            nodes.append(_Node(n.op_type, list(n.input), n.output[0], attrs))
        if fuse_bn:
            nodes = self._fuse_conv_bn(nodes, consts)

        # only the constants the remaining nodes use become buffers
        used = {i for n in nodes for i in n.inputs if i in consts}
        self._names = {}
        for k, name in enumerate(sorted(used)):
            buf = f"c{k}"
            self._names[name] = buf
            self.register_buffer(buf, torch.from_numpy(np.ascontiguousarray(consts[name], np.float32)
                                                       if consts[name].dtype.kind == "f" else consts[name]))
        self._nodes = nodes

    # --- load-time folding ---------------------------------------------------------------
    @staticmethod
    def _fold(op: str, args: list, attrs: dict) -> np.ndarray:
        if op == "DequantizeLinear":
            return dequantize_linear(args[0], args[1], args[2] if len(args) > 2 else None,
                                     attrs.get("axis", 1), attrs.get("block_size", 0))
        if op == "Reshape":
            return args[0].reshape(args[1].astype(np.int64))
        if op == "Constant":
            from onnx import numpy_helper
            return numpy_helper.to_array(attrs["value"])
        raise ValueError(f"cannot constant-fold ONNX operator {op}")

    @staticmethod
    def _fuse_conv_bn(nodes: list[_Node], consts: dict[str, np.ndarray]) -> list[_Node]:
        uses: dict[str, int] = {}
        for n in nodes:
            for i in n.inputs:
                uses[i] = uses.get(i, 0) + 1
        out: list[_Node] = []
        k = 0
        while k < len(nodes):
            n = nodes[k]
            nxt = nodes[k + 1] if k + 1 < len(nodes) else None
            if (n.op == "Conv" and nxt is not None and nxt.op == "BatchNormalization"
                    and nxt.inputs[0] == n.output and uses.get(n.output, 0) == 1
                    and all(i in consts for i in nxt.inputs[1:])):
                gamma, beta, mean, var = (consts[i].astype(np.float64) for i in nxt.inputs[1:5])
                scale = gamma / np.sqrt(var + nxt.attrs.get("epsilon", 1e-5))
                w = consts[n.inputs[1]].astype(np.float64)
                b = consts[n.inputs[2]].astype(np.float64) if len(n.inputs) > 2 else np.zeros(w.shape[0])
                wn, bn = n.output + "/fused_w", n.output + "/fused_b"
                consts[wn] = (w * scale[:, None, None, None]).astype(np.float32)
                consts[bn] = ((b - mean) * scale + beta).astype(np.float32)
                out.append(_Node("Conv", [n.inputs[0], wn, bn], nxt.output, n.attrs))
                k += 2
                continue
            out.append(n)
            k += 1
        return out

    # --- cached state --------------------------------------------------------------------
    def state(self) -> dict:
        """The folded graph as plain data (tensors, lists, dicts): ``from_state`` rebuilds it."""
        return {"input": self.input_name, "output": self.output_name, "names": dict(self._names),
                "nodes": [{"op": n.op, "inputs": n.inputs, "output": n.output, "attrs": n.attrs} for n in self._nodes],
                "buffers": {k: v for k, v in self.named_buffers()}}

    @classmethod
    def from_state(cls, st: dict) -> "OnnxModule":
        m = cls.__new__(cls)
        torch.nn.Module.__init__(m)
        m.input_name, m.output_name, m._names = st["input"], st["output"], dict(st["names"])
        m._nodes = [_Node(n["op"], list(n["inputs"]), n["output"], dict(n["attrs"])) for n in st["nodes"]]
        for k, v in st["buffers"].items():
            m.register_buffer(k, v)
        return m

    # --- run -----------------------------------------------------------------------------
    def _get(self, env: dict, name: str) -> torch.Tensor:
        buf = self._names.get(name)
        return getattr(self, buf) if buf is not None else env[name]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        env = {self.input_name: x}
        for n in self._nodes:
            a = [self._get(env, i) for i in n.inputs if i != ""]
            env[n.output] = self._run(n, a)
        return env[self.output_name]

    @staticmethod
    def _run(n: _Node, a: list[torch.Tensor]) -> torch.Tensor:
        op, at = n.op, n.attrs
        if op == "Conv":
            pads = at.get("pads", [0, 0, 0, 0])
            if pads[:2] != pads[2:]:
                raise ValueError("asymmetric Conv padding is not supported")
            return F.conv2d(a[0], a[1], a[2] if len(a) > 2 else None, stride=tuple(at.get("strides", [1, 1])),
                            padding=tuple(pads[:2]), dilation=tuple(at.get("dilations", [1, 1])),
                            groups=at.get("group", 1))
        if op == "BatchNormalization":
            return F.batch_norm(a[0], a[3], a[4], a[1], a[2], training=False, eps=at.get("epsilon", 1e-5))
        if op == "PRelu":
            slope = a[1]
            return torch.where(a[0] >= 0, a[0], a[0] * slope)
        if op == "Relu":
            return F.relu(a[0])
        if op == "Sub":
            return a[0] - a[1]
        if op == "Mul":
            return a[0] * a[1]
        if op == "Add":
            return a[0] + a[1]
        if op == "Dropout":
            return a[0]                      # inference: identity
        if op == "Flatten":
            return torch.flatten(a[0], start_dim=at.get("axis", 1))
        if op == "Gemm":
            A = a[0].transpose(-1, -2) if at.get("transA", 0) else a[0]
            B = a[1].transpose(-1, -2) if at.get("transB", 0) else a[1]
            y = at.get("alpha", 1.0) * (A @ B)
            return y + at.get("beta", 1.0) * a[2] if len(a) > 2 else y
        raise ValueError(f"unsupported ONNX operator {op}")


def load_cached(path: str | Path, cache_dir: str | Path | None, fuse_bn: bool = True) -> OnnxModule:
    """``OnnxModule(path)``, through a cache file in ``cache_dir`` (None: no cache) named by
    the ONNX file's SHA-256. A missing, stale or unreadable cache is rebuilt; the cache is
    written to a temporary name and renamed, so concurrent processes never read half a file."""
    import hashlib
    import os
    path = Path(path)
    if cache_dir is None:
        return OnnxModule(path, fuse_bn=fuse_bn)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:20]
    cache = Path(cache_dir) / f"{path.stem}-{digest}{'-bn' if fuse_bn else ''}.pt"
    if cache.is_file():
        try:
            return OnnxModule.from_state(torch.load(cache, weights_only=True))
        except Exception:                      # noqa: BLE001 - any unreadable cache is rebuilt
            pass
    m = OnnxModule(path, fuse_bn=fuse_bn)
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_name(f"{cache.name}.{os.getpid()}.tmp")
        torch.save(m.state(), tmp)
        os.replace(tmp, cache)
    except OSError:                            # a read-only home: run without the cache
        pass
    return m
