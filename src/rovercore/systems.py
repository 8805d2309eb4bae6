"""Standard systems, as ControlAffineDynamics: the taxiing aircraft (3-D and its exact 2-D
reduction) and the Dubins car.

Parameters are traced (``params``), so a new speed neither recompiles nor stops vmap.
States are in m and rad, controls in rad/s, time in s.
"""

from __future__ import annotations

import jax.numpy as jnp

from .dynamics import ControlAffineDynamics

__all__ = ["taxiing_aircraft", "taxiing_aircraft_2d", "dubins_car", "is_dubins_car"]


def _taxi_f0(x, t, p):
    return jnp.stack([p["v"] * jnp.sin(x[2]), p["v"] * jnp.cos(x[2]), jnp.zeros_like(x[0])])


def _taxi_G(x, t, p):
    return jnp.array([[0.0], [0.0], [1.0]], dtype=x.dtype)


def _taxi2_f0(x, t, p):
    return jnp.stack([p["v"] * jnp.sin(x[1]), jnp.zeros_like(x[0])])


def _taxi2_G(x, t, p):
    return jnp.array([[0.0], [1.0]], dtype=x.dtype)


def taxiing_aircraft(v: float = 5.0, u_max: float = 10.0) -> ControlAffineDynamics:
    """Aircraft taxiing: state (p_x [m] crosstrack, p_y [m] downtrack, theta [rad] heading error).

    p_x' = v sin(theta), p_y' = v cos(theta), theta' = u, |u| <= u_max (rad/s). The
    default u_max = 10 rad/s never binds for the paper's gains and error bounds; it
    only keeps the actuator range finite.
    """
    return ControlAffineDynamics(_taxi_f0, _taxi_G, [-u_max], [u_max], params={"v": jnp.float32(v)})


def taxiing_aircraft_2d(v: float = 5.0, u_max: float = 10.0) -> ControlAffineDynamics:
    """The exact reduction of ``taxiing_aircraft`` to (p_x [m], theta [rad]): nothing depends on p_y.

    p_x' = v sin(theta), theta' = u, |u| <= u_max (v in m/s, u in rad/s).
    """
    return ControlAffineDynamics(_taxi2_f0, _taxi2_G, [-u_max], [u_max], params={"v": jnp.float32(v)})


def _dubins_f0(x, t, p):
    return jnp.stack([p["v"] * jnp.cos(x[2]), p["v"] * jnp.sin(x[2]), jnp.zeros_like(x[0])])


def _dubins_G(x, t, p):
    return jnp.array([[0.0], [0.0], [1.0]], dtype=x.dtype)


def _dubins_exact_step(x, u, dt, p):
    """The Dubins flow with w held for dt: an arc, p += v dt sinc(w dt / 2) (cos, sin)(theta + w dt / 2).

    ``ControlAffineDynamics.step``'s closed form for a held control (a zero-order hold). The
    falsifiers and rollouts do not use it: their loop re-evaluates the control at every RK4
    stage (``dynamics.loop_step``)."""
    z = 0.5 * dt * u[0]
    # sin(z) / z; its series to z^4 is exact in float32 for |z| < 0.05 (remainder < z^6 / 5040)
    series = 1.0 - z * z / 6.0 + z ** 4 / 120.0
    sinc = jnp.where(jnp.abs(z) < 0.05, series, jnp.sin(z) / jnp.where(jnp.abs(z) < 0.05, 1.0, z))
    mid = x[2] + z
    s = p["v"] * dt * sinc
    return jnp.stack([x[0] + s * jnp.cos(mid), x[1] + s * jnp.sin(mid), x[2] + 2.0 * z])


def dubins_car(v: float = 1.0, w_max: float = 1.0) -> ControlAffineDynamics:
    """Dubins car: (p_x [m], p_y [m], theta [rad]); p_x' = v cos, p_y' = v sin, theta' = w, |w| <= w_max
    (v in m/s, w in rad/s). ``exact_step`` is the arc of a held w (for ``step``); a specialised
    kernel can tell this system apart with ``is_dubins_car``."""
    return ControlAffineDynamics(_dubins_f0, _dubins_G, [-w_max], [w_max], params={"v": jnp.float32(v)},
                                 exact_step=_dubins_exact_step)


def is_dubins_car(dynamics) -> bool:
    """True when ``dynamics`` was built by ``dubins_car`` (any v, w_max): its f0 and G are this
    module's and its params hold the speed "v" (m/s). A disturbance term is not checked."""
    return (getattr(dynamics, "f0", None) is _dubins_f0 and getattr(dynamics, "G", None) is _dubins_G
            and isinstance(getattr(dynamics, "params", None), dict) and "v" in dynamics.params)
