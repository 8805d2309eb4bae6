"""Monte Carlo kernel backends: compiled rollouts that ``monte_carlo`` can run instead of JAX.

A backend implements the ``MonteCarloKernel`` protocol and registers itself with
``register_kernel`` when its package is imported (a case study's kernel lives beside the
case). ``monte_carlo(backend=...)`` then picks it through ``choose_kernel``: by name, or
with "auto" the first registered kernel that is available on this device and supports the
problem. A kernel draws the same counter stream as the JAX path (``monte_carlo``'s
``_stream`` and ``_uniform_pm1``) and returns each rollout's min l; ``monte_carlo``
replays each state's chosen sample through ``simulate`` and confirms it with ``replay``,
so a kernel affects speed and which samples are chosen, never what is reported as
falsified. A kernel takes one error box per piece of the continuous loop: a state-dependent
bound or a controller period (the zero-order hold) always runs on JAX (``choose_kernel``).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["MonteCarloKernel", "register_kernel", "registered_kernels", "choose_kernel"]


@runtime_checkable
class MonteCarloKernel(Protocol):
    """What a Monte Carlo kernel backend provides.

    Attributes:
        name: the backend's name, e.g. "numba"; ``monte_carlo(backend=name)`` selects it.
        lanes: rollouts per block; ``monte_carlo`` pads each state's samples to whole blocks.
        description: for the method label, e.g. "numba CPU kernel".
    """

    name: str
    lanes: int
    description: str

    def available(self) -> bool:
        """Whether "auto" may pick it: installed and faster than JAX on this device."""
        ...

    def unsupported_reason(self, dynamics, controller, failure, dt) -> str | None:
        """None when the kernel runs this problem with pieces of length ``dt`` (s; a float or
        a (K,) array), else why not, for the error of an explicit ``backend=name`` (a missing
        dependency included, e.g. "numba is not installed (pip install numba)")."""
        ...

    def minima(self, dynamics, controller, failure, states, sids, js, seed, ebar, lengths,
               speed_bound) -> np.ndarray:
        """min l (R,) of R rollouts: start ``states`` (R, n), state ids ``sids`` (R,) and sample
        ids ``js`` (R,) of the counter stream of ``seed``, ``ebar`` (K, n) float64 the pieces'
        admissible bounds, ``lengths`` the pieces' lengths (s; a float when all are equal,
        else (K,)), ``speed_bound``: the kernel may stop rollouts that can no longer fail."""
        ...


_KERNELS: dict[str, MonteCarloKernel] = {}


def register_kernel(kernel: MonteCarloKernel) -> None:
    """Make ``kernel`` selectable by its name (and by "auto"); registering a name again
    replaces the earlier kernel (a module imported twice)."""
    missing = [a for a in ("name", "lanes", "description", "available", "unsupported_reason", "minima")
               if not hasattr(kernel, a)]
    if missing:
        raise TypeError(f"a Monte Carlo kernel needs {', '.join(missing)} (see falsify.backends.MonteCarloKernel)")
    if kernel.name in ("auto", "jax"):
        raise ValueError(f"the kernel name {kernel.name!r} is reserved; choose another")
    if int(kernel.lanes) < 1:
        raise ValueError(f"a kernel's lanes must be >= 1, got {kernel.lanes}")
    _KERNELS[kernel.name] = kernel


def registered_kernels() -> tuple:
    """The registered kernels, in registration order."""
    return tuple(_KERNELS.values())


def choose_kernel(backend: str, dynamics, controller, failure, dt, *, error=None,
                  controller_period: float | None = None) -> MonteCarloKernel | None:
    """The kernel ``monte_carlo(backend=backend)`` runs on, or None for the JAX path.

    "jax": None. "auto": the first registered kernel that is ``available()`` and supports
    the problem, else None. A registered kernel's name: that kernel, or a ValueError with
    its ``unsupported_reason``. Any other name: a ValueError listing the registered ones.
    A state-dependent ``error`` or a ``controller_period`` (s) is no kernel's (the protocol's
    ``minima`` takes a box per piece of the continuous loop): "auto" gives None, a name a
    ValueError.
    """
    if backend == "jax":
        return None
    mode = ("a state-dependent error bound" if getattr(error, "state_dependent", False) else
            f"a controller period ({controller_period} s, the zero-order hold)" if controller_period is not None
            else None)
    if mode is not None:
        if backend == "auto":
            return None
        if backend not in _KERNELS:
            names = ", ".join(repr(k) for k in _KERNELS) or "none registered"
            raise ValueError(f"backend must be 'auto', 'jax' or a registered kernel ({names}), got {backend!r}")
        raise ValueError(f"backend={backend!r} cannot run {mode}: a kernel takes one error box per piece of the "
                         "continuous loop; use backend='jax' (or 'auto')")
    if backend == "auto":
        for kernel in _KERNELS.values():
            if kernel.unsupported_reason(dynamics, controller, failure, dt) is None and kernel.available():
                return kernel
        return None
    kernel = _KERNELS.get(backend)
    if kernel is None:
        names = ", ".join(repr(k) for k in _KERNELS) or "none registered"
        raise ValueError(f"backend must be 'auto', 'jax' or a registered kernel ({names}), got {backend!r}; "
                         "a kernel registers itself when the package that defines it is imported")
    why = kernel.unsupported_reason(dynamics, controller, failure, dt)
    if why is not None:
        raise ValueError(f"backend={backend!r} cannot run this problem: {why}; use backend='jax' (or 'auto')")
    return kernel
