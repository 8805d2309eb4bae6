"""Feed-forward neural-network controllers, their readers and writers.

``MLPController``: u = clip(out_scale * N(normalise(embed(x_hat))) + out_offset), with
N affine layers and activations (relu, leaky_relu, tanh, sigmoid, identity). Every
stage is part of the bound computation (``rovercore.bounds.nn``):

* ``embed``: each periodic input theta listed in ``periodic_inputs`` is replaced by
  (sin theta, cos theta), in place;
* ``normalise``: (z - in_mean) / in_std, then, as NNet files do, an optional clip of the
  raw input to [in_min, in_max] before it;
* output scaling and the actuator clamp [u_lo, u_hi].

Readers: ONNX (``from_onnx``), NNet (``from_nnet``), PyTorch ``nn.Sequential``
(``from_torch``, torch optional), our own ``.npz`` + JSON (``load``). Files are data:
parsed and validated, never unpickled.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._util import digest
from ..bounds.nn_control_set import ENGINES, METHODS, network_node_bounds, network_range_bounds
from ..bounds.range import RangeBounds
from ..grid import Grid
from .base import Controller, check_control_count
from .onnx_io import read_onnx, write_onnx

__all__ = ["MLPController", "NetworkBounds", "ACTIVATIONS"]

ACTIVATIONS = ("relu", "leaky_relu", "tanh", "sigmoid", "identity")
"""The supported activation names."""


def activate(name: str, z, slope: float = 0.01):
    if name == "relu":
        return jnp.maximum(z, 0.0)
    if name == "leaky_relu":
        return jnp.where(z >= 0, z, slope * z)
    if name == "tanh":
        return jnp.tanh(z)
    if name == "sigmoid":
        return jax.nn.sigmoid(z)
    if name == "identity":
        return z
    raise ValueError(f"unknown activation {name!r}; use one of {ACTIVATIONS}")


@dataclass(frozen=True)
class NetworkBounds:
    """How a network's control set is bounded (``MLPController.bounds``).

    Args:
        method: "cells" (bound every grid cell once, then the window min/max over the cells
            each error box touches; default), "box" (one bound call per node on its whole
            error box, the paper's way) or "cells+box" (the intersection of both: each is
            sound, so their intersection is, and it is the tighter of the two wherever the
            cells are coarse next to the box; one extra bound call per node and slice).
        bound: the engine, "crown" (default), "crown_ibp", "ibp" or "auto_lirpa" (optional
            backend, if installed).
        cell_subdivision: for "cells": split each grid cell this many times per axis (an
            int >= 1, one int per axis, or "auto") so the touched cells reach less past the
            error box; costs that factor more cell bounds.
    """

    method: str = "cells"
    bound: str = "crown"
    cell_subdivision: Any = 1

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"NetworkBounds method must be one of {METHODS}, got {self.method!r}")
        if self.bound not in ENGINES:
            raise ValueError(f"NetworkBounds bound must be one of {ENGINES}, got {self.bound!r}")
        sub = self.cell_subdivision
        if isinstance(sub, str):
            if sub != "auto":
                raise ValueError(f"cell_subdivision must be an int, one int per axis or 'auto', got {sub!r}")
            return
        values = np.atleast_1d(np.asarray(sub))
        if values.ndim != 1 or values.size == 0 or not np.issubdtype(values.dtype, np.number) or np.any(
                values < 1) or not np.all(values == np.round(values)):
            raise ValueError(f"cell_subdivision must be positive integers (an int, one per axis) or 'auto', "
                             f"got {sub!r}")
        # hashable (the settings are static metadata of the controller's pytree)
        object.__setattr__(self, "cell_subdivision", int(values[0]) if np.ndim(sub) == 0 else
                           tuple(int(v) for v in values))


def _vec(v, n, name, default):
    if v is None:
        return np.full(n, default, np.float32)
    a = np.atleast_1d(np.asarray(v, np.float32))
    if a.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got shape {a.shape}")
    if not np.all(np.isfinite(a)) and default not in (np.inf, -np.inf):
        raise ValueError(f"{name} must be finite")
    return a


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MLPController(Controller):
    """A feed-forward network controller (see the module docstring).

    Args:
        weights: list of (W (out, in), b (out,)) per affine layer.
        activations: one name per layer (the last is usually "identity").
        n_inputs: dimension of the raw input x_hat (the state).
        periodic_inputs: indices of raw inputs embedded as (sin, cos).
        in_min, in_max: optional clip of the raw input (NNet semantics).
        in_mean, in_std: normalisation of the embedded input.
        out_scale, out_offset: u = out_scale * y + out_offset.
        u_lo, u_hi: actuator clamp (infinite by default; the dynamics' limits apply too).
        leaky_slope: slope of leaky_relu for negative inputs.
        name: a label for reports.
        bounds: how its control set is bounded (``NetworkBounds``; ``with_bounds``).
    """

    weights: Any
    activations: tuple = field(metadata=dict(static=True))
    n_inputs: int = field(metadata=dict(static=True))
    periodic_inputs: tuple = field(default=(), metadata=dict(static=True))
    in_min: Any = None
    in_max: Any = None
    in_mean: Any = None
    in_std: Any = None
    out_scale: Any = None
    out_offset: Any = None
    u_lo: Any = None
    u_hi: Any = None
    leaky_slope: float = field(default=0.01, metadata=dict(static=True))
    name: str = field(default="mlp", metadata=dict(static=True))
    bounds: NetworkBounds = field(default=NetworkBounds(), metadata=dict(static=True))

    def __post_init__(self):
        w = self.weights
        if isinstance(w, (list, tuple)) and w and isinstance(w[0], (list, tuple)) and not isinstance(
                w[0][0], jax.core.Tracer) and isinstance(w[0][0], (np.ndarray, list, jax.Array)):
            self._validate()

    # ------------------------------------------------------------- structure
    def _validate(self):
        ws = [(np.asarray(W, np.float32), np.asarray(b, np.float32)) for W, b in self.weights]
        if len(ws) != len(self.activations):
            raise ValueError(f"{len(ws)} layers but {len(self.activations)} activations")
        for a in self.activations:
            if a not in ACTIVATIONS:
                raise ValueError(f"unknown activation {a!r}; supported: {ACTIVATIONS}")
        d = self.n_features
        for k, (W, b) in enumerate(ws):
            if W.ndim != 2 or b.shape != (W.shape[0],):
                raise ValueError(f"layer {k}: W must be (out, in) and b (out,), got {W.shape}, {b.shape}")
            if W.shape[1] != d:
                raise ValueError(f"layer {k} expects {W.shape[1]} inputs but receives {d}")
            if not (np.all(np.isfinite(W)) and np.all(np.isfinite(b))):
                raise ValueError(f"layer {k} has non-finite weights")
            d = W.shape[0]
        for i in self.periodic_inputs:
            if not 0 <= i < self.n_inputs:
                raise ValueError(f"periodic input {i} out of range for {self.n_inputs} inputs")
        m, nf = ws[-1][0].shape[0], self.n_features
        fix = lambda v, n, default: jnp.asarray(_vec(v, n, "", default))
        object.__setattr__(self, "weights", [(jnp.asarray(W), jnp.asarray(b)) for W, b in ws])
        object.__setattr__(self, "in_min", fix(self.in_min, self.n_inputs, -np.inf))
        object.__setattr__(self, "in_max", fix(self.in_max, self.n_inputs, np.inf))
        object.__setattr__(self, "in_mean", fix(self.in_mean, nf, 0.0))
        std = _vec(self.in_std, nf, "in_std", 1.0)
        if np.any(std <= 0):
            raise ValueError("in_std must be > 0")
        object.__setattr__(self, "in_std", jnp.asarray(std))
        object.__setattr__(self, "out_scale", fix(self.out_scale, m, 1.0))
        object.__setattr__(self, "out_offset", fix(self.out_offset, m, 0.0))
        object.__setattr__(self, "u_lo", fix(self.u_lo, m, -np.inf))
        object.__setattr__(self, "u_hi", fix(self.u_hi, m, np.inf))

    @property
    def n_features(self) -> int:
        """Inputs of the first affine layer (after the sin/cos embedding)."""
        return self.n_inputs + len(self.periodic_inputs)

    @property
    def m(self) -> int:
        """Number of outputs (controls)."""
        return int(self.weights[-1][0].shape[0])

    @property
    def shapes(self) -> list[int]:
        """Widths of the layers, input features first."""
        return [self.n_features] + [int(W.shape[0]) for W, _ in self.weights]

    def embed(self, x):
        """Raw inputs (..., n) -> features (..., n_features): periodic inputs become (sin, cos)."""
        if not self.periodic_inputs:
            return x
        parts = []
        for i in range(self.n_inputs):
            xi = x[..., i:i + 1]
            parts += [jnp.sin(xi), jnp.cos(xi)] if i in self.periodic_inputs else [xi]
        return jnp.concatenate(parts, axis=-1)

    def features(self, x):
        """Raw inputs (..., n) -> normalised features (..., n_features)."""
        x = jnp.clip(x, self.in_min, self.in_max)
        return (self.embed(x) - self.in_mean) / self.in_std

    def network(self, z):
        """The affine layers and activations on features (..., n_features) -> (..., m)."""
        for (W, b), a in zip(self.weights, self.activations):
            z = activate(a, z @ W.T + b, self.leaky_slope)
        return z

    def __call__(self, x):
        """u for a batch of estimates (..., n) -> (..., m)."""
        x = jnp.asarray(x, jnp.float32)
        if x.shape[-1] != self.n_inputs:
            raise ValueError(f"the network takes {self.n_inputs} inputs, got shape {x.shape}")
        y = self.network(self.features(x))
        return jnp.clip(y * self.out_scale + self.out_offset, self.u_lo, self.u_hi)

    def one(self, xhat):
        """u at one estimate (n,) -> (m,)."""
        return self(xhat[None])[0]

    def describe(self) -> dict:
        """Type, name, layer widths, activations and periodic inputs."""
        return {"type": "MLPController", "name": self.name, "layers": self.shapes,
                "activations": list(self.activations), "periodic_inputs": list(self.periodic_inputs)}

    def fingerprint(self) -> dict:
        """``describe()`` and the weights' and input clip's digests (not the bound settings)."""
        arrays = [a for W, b in self.weights for a in (W, b)]
        return {"type": "MLPController", "describe": self.describe(), "weights_digest": digest(*arrays),
                "scaling_digest": digest(self.in_min, self.in_max)}

    # ------------------------------------------------------------ the protocol
    def with_bounds(self, **settings) -> "MLPController":
        """A copy whose control sets use other ``NetworkBounds`` settings (method=, bound=,
        cell_subdivision=); the others stay."""
        return replace(self, bounds=replace(self.bounds, **settings))

    def check(self, grid: Grid, dynamics=None) -> int:
        """m, after refusing a grid whose axis count differs from the network's inputs or
        dynamics with another control count."""
        if self.n_inputs != grid.ndim:
            raise ValueError(f"the network takes {self.n_inputs} inputs, the grid has {grid.ndim} axes")
        return check_control_count(self.name, self.m, dynamics)

    def range_bounds(self, grid: Grid, ebars, u_lo, u_hi, *, progress: bool = True,
                     parallel: dict | None = None) -> RangeBounds:
        """Sound bounds (n_boxes, *grid.shape, m) over the error boxes ebars (n_boxes, n) by the
        ``bounds`` settings (``bounds.nn_control_set.network_range_bounds``): conservative."""
        b = self.bounds
        return network_range_bounds(self, grid, np.asarray(ebars), u_lo, u_hi, b.method, b.bound,
                                    b.cell_subdivision, progress, parallel)

    # --------------------------------------------------------------- our format
    def node_range_bounds(self, grid: Grid, boxes, u_lo, u_hi, *, progress: bool = True,
                          parallel: dict | None = None) -> RangeBounds | None:
        """With ``bounds.method == "cells"``: every grid cell bounded once, then the cells each
        node's own box touches (``bounds.nn_control_set.network_node_bounds``; boxes
        (n_slices, *grid.shape, n)); None with "box" or "cells+box" (the level boxes then go
        through ``range_bounds``)."""
        b = self.bounds
        if b.method != "cells":
            return None
        return network_node_bounds(self, grid, boxes, u_lo, u_hi, b.bound, b.cell_subdivision, progress, parallel)

    def save(self, path) -> str:
        """Weights to .npz (numbers only) plus a JSON header in the same archive."""
        path = os.fspath(path)
        arrays = {f"W{k}": np.asarray(W) for k, (W, _) in enumerate(self.weights)}
        arrays.update({f"b{k}": np.asarray(b) for k, (_, b) in enumerate(self.weights)})
        for name in ("in_min", "in_max", "in_mean", "in_std", "out_scale", "out_offset", "u_lo", "u_hi"):
            arrays[name] = np.asarray(getattr(self, name))
        header = {"format": "rovercore-mlp-1", "activations": list(self.activations), "n_inputs": self.n_inputs,
                  "periodic_inputs": list(self.periodic_inputs), "leaky_slope": self.leaky_slope,
                  "name": self.name, "layers": len(self.weights)}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        tmp = path + ".tmp.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path) -> "MLPController":
        """Read a file written by ``save``."""
        with np.load(os.fspath(path), allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            if header.get("format") != "rovercore-mlp-1":
                raise ValueError(f"{path}: not a rovercore MLP file")
            k = header["layers"]
            ws = [(z[f"W{i}"], z[f"b{i}"]) for i in range(k)]
            extra = {n: z[n] for n in ("in_min", "in_max", "in_mean", "in_std", "out_scale", "out_offset",
                                       "u_lo", "u_hi")}
        return cls(ws, tuple(header["activations"]), header["n_inputs"], tuple(header["periodic_inputs"]),
                   leaky_slope=header["leaky_slope"], name=header["name"], **extra)

    # -------------------------------------------------------------------- NNet
    @classmethod
    def from_nnet(cls, path) -> "MLPController":
        """Read the NNet text format (ACAS Xu, Marabou, NNV): ReLU hidden layers, linear output,
        input clipping to [min, max], normalisation by (mean, range), output de-normalisation."""
        with open(path) as fh:
            lines = [ln.strip() for ln in fh if ln.strip() and not ln.lstrip().startswith("//")]

        def nums(line):
            return [float(v) for v in line.replace(",", " ").split()]

        try:
            n_layers, n_in, n_out, _ = (int(v) for v in nums(lines[0])[:4])
            sizes = [int(v) for v in nums(lines[1])[: n_layers + 1]]
            mins, maxs = nums(lines[3])[:n_in], nums(lines[4])[:n_in]
            means, ranges = nums(lines[5])[: n_in + 1], nums(lines[6])[: n_in + 1]
            pos = 7
            ws = []
            for k in range(n_layers):
                W = np.array([nums(lines[pos + r])[: sizes[k]] for r in range(sizes[k + 1])], np.float32)
                pos += sizes[k + 1]
                b = np.array([nums(lines[pos + r])[0] for r in range(sizes[k + 1])], np.float32)
                pos += sizes[k + 1]
                ws.append((W, b))
        except (IndexError, ValueError) as exc:
            raise ValueError(f"{path}: not a valid NNet file ({exc})") from exc
        if sizes[0] != n_in or sizes[-1] != n_out:
            raise ValueError(f"{path}: layer sizes {sizes} disagree with {n_in} inputs and {n_out} outputs")
        acts = tuple(["relu"] * (n_layers - 1) + ["identity"])
        return cls(ws, acts, n_in, (), in_min=mins, in_max=maxs, in_mean=means[:n_in], in_std=ranges[:n_in],
                   out_scale=[ranges[-1]] * n_out, out_offset=[means[-1]] * n_out,
                   name=os.path.basename(os.fspath(path)))

    # -------------------------------------------------------------------- ONNX
    @classmethod
    def from_onnx(cls, path) -> "MLPController":
        """Read an ONNX feed-forward network (``onnx_io.read_onnx``; onnx optional)."""
        return read_onnx(cls, path)

    def to_onnx(self, path) -> str:
        """Write the network as ONNX (``onnx_io.write_onnx``; onnx optional)."""
        return write_onnx(self, path)

    # ------------------------------------------------------------------- torch
    @classmethod
    def from_torch(cls, module, n_inputs: int | None = None, **kwargs) -> "MLPController":
        """From a torch ``nn.Sequential`` of Linear and activation modules (torch optional)."""
        try:
            # torch deferred: optional and heavy, only this reader needs it
            import torch  # noqa: F401
            from torch import nn
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError("from_torch needs PyTorch: pip install 'rovercore[torch]'") from exc
        ws, acts = [], []
        names = {nn.ReLU: "relu", nn.Tanh: "tanh", nn.Sigmoid: "sigmoid", nn.Identity: "identity",
                 nn.LeakyReLU: "leaky_relu"}
        slope = 0.01
        for k, mod in enumerate(module):
            if isinstance(mod, nn.Linear):
                if len(ws) > len(acts):
                    acts.append("identity")
                b = mod.bias.detach().numpy() if mod.bias is not None else np.zeros(mod.out_features)
                ws.append((mod.weight.detach().numpy(), b))
            elif type(mod) in names:
                if len(ws) != len(acts) + 1:
                    raise ValueError(f"module {k} ({type(mod).__name__}) does not follow a Linear layer")
                if isinstance(mod, nn.LeakyReLU):
                    slope = float(mod.negative_slope)
                acts.append(names[type(mod)])
            else:
                raise ValueError(f"module {k} ({type(mod).__name__}) is not supported: use Linear, ReLU, "
                                 "LeakyReLU, Tanh, Sigmoid or Identity")
        if len(ws) > len(acts):
            acts.append("identity")
        n_in = ws[0][0].shape[1] if n_inputs is None else n_inputs
        return cls(ws, tuple(acts), n_in, leaky_slope=slope, **kwargs)
