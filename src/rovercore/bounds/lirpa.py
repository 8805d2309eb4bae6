"""Optional bound engine: auto_LiRPA's CROWN, when the package is importable.

auto_LiRPA cannot be installed from PyPI here (its release needs torch < 1.13), so it
is never required; where it is present this gives a second, independent CROWN to
compare with ``rovercore.bounds.crown`` (the network part: the embedding,
normalisation and output stages are handled as in ``bounds.nn``).
"""

from __future__ import annotations

import numpy as np

from .nn import _output, _widen, feature_box

__all__ = ["available", "crown_auto_lirpa"]


def available() -> bool:
    """True when auto_LiRPA and torch can be imported."""
    try:
        # auto_LiRPA and torch deferred: optional and heavy, only this engine needs them
        import auto_LiRPA  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def _to_torch(ctrl):
    # torch deferred: optional and heavy, only this engine needs it
    import torch
    from torch import nn as tnn

    mods = []
    acts = {"relu": tnn.ReLU, "tanh": tnn.Tanh, "sigmoid": tnn.Sigmoid}
    for (W, b), a in zip(ctrl.weights, ctrl.activations):
        lin = tnn.Linear(W.shape[1], W.shape[0])
        lin.weight.data = torch.tensor(np.asarray(W), dtype=torch.float32)
        lin.bias.data = torch.tensor(np.asarray(b), dtype=torch.float32)
        mods.append(lin)
        if a == "leaky_relu":
            mods.append(tnn.LeakyReLU(ctrl.leaky_slope))
        elif a in acts:
            mods.append(acts[a]())
    return tnn.Sequential(*mods)


def crown_auto_lirpa(ctrl, lo, hi):
    """auto_LiRPA backward CROWN bounds (lower, upper) (B, m) for boxes (B, n)."""
    if not available():
        raise ImportError("auto_LiRPA (and torch) are not installed; use rovercore.bounds.crown")
    # torch and auto_LiRPA deferred: optional and heavy, only this engine needs them
    import torch
    from auto_LiRPA import BoundedModule, BoundedTensor, PerturbationLpNorm

    zl, zu = (np.asarray(v, np.float32) for v in feature_box(ctrl, np.asarray(lo, np.float32),
                                                              np.asarray(hi, np.float32)))
    model = BoundedModule(_to_torch(ctrl), torch.zeros(1, zl.shape[-1]))
    c = torch.tensor((zl + zu) / 2)
    ptb = PerturbationLpNorm(norm=np.inf, x_L=torch.tensor(zl), x_U=torch.tensor(zu))
    yl, yu = model.compute_bounds(x=(BoundedTensor(c, ptb),), method="backward")
    return _widen(*_output(ctrl, yl.detach().numpy(), yu.detach().numpy()))
