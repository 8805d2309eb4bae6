"""Air3D (REFERENCE 1.4) against hj_reachability on the same grid and scheme."""

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc

hj = pytest.importorskip("hj_reachability")


def hj_air3d(accuracy):
    class Air3d(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            box = hj.sets.Box(jnp.array([-1.0]), jnp.array([1.0]))
            super().__init__("max", "min", box, box)

        def open_loop_dynamics(self, s, t):
            return jnp.array([-5.0 + 5.0 * jnp.cos(s[2]), 5.0 * jnp.sin(s[2]), 0.0])

        def control_jacobian(self, s, t):
            return jnp.array([[s[1]], [-s[0]], [-1.0]])

        def disturbance_jacobian(self, s, t):
            return jnp.array([[0.0], [0.0], [1.0]])

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array([-6.0, -10.0, 0.0]), jnp.array([20.0, 10.0, 2 * jnp.pi])), (51, 40, 50),
        periodic_dims=2)
    v0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - 5
    ss = hj.SolverSettings.with_accuracy(accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    return np.asarray(hj.solve(ss, Air3d(), grid, jnp.array([0.0, -2.8]), v0, progress_bar=False)[-1])


def ours_air3d(accuracy):
    dyn = rc.ControlAffineDynamics(
        lambda x, t: jnp.array([-5.0 + 5.0 * jnp.cos(x[2]), 5.0 * jnp.sin(x[2]), 0.0]),
        lambda x, t: jnp.array([[x[1]], [-x[0]], [-1.0]]), [-1.0], [1.0],
        Gd=lambda x, t: jnp.array([[0.0], [0.0], [1.0]]), d_lo=[-1.0], d_hi=[1.0], control="max",
        disturbance="min")
    g = rc.Grid([-6, -10, 0], [20, 10, 2 * np.pi], (51, 40, 50), periodic_dims=2)
    l = np.linalg.norm(g.states()[..., :2], axis=-1) - 5
    return np.asarray(rc.solve(dyn, g, l, [0.0, -2.8], accuracy=accuracy, progress=False).values[-1])


# ENO2's stencil choice is a discontinuous function of the data, so round-off can
# flip it at a few nodes; WENO5's weights are smooth. Hence the looser medium bound.
@pytest.mark.parametrize("accuracy, near_tol", [("very_high", 1e-4), ("medium", 1e-3)])
def test_air3d_matches_hj_reachability(accuracy, near_tol):
    ours, theirs = ours_air3d(accuracy), hj_air3d(accuracy)
    diff = np.abs(ours - theirs)
    # Same derivatives, flux and step schedule: near the zero level (where the BRT is
    # decided) the two agree to float32 round-off accumulated over ~360 steps.
    assert diff[np.abs(theirs) < 1.0].max() < near_tol
    # In the extrapolated boundary layers (values ~15, far from the set), operation-order
    # differences are amplified by the sign-preserving extrapolation; still small.
    assert diff.max() < 0.05
    masks_differ = int(((ours <= 0) != (theirs <= 0)).sum())
    assert masks_differ <= 5
    # The Level Set Toolbox reference has 25.84 % of nodes in the BRT.
    assert abs((ours <= 0).mean() - 0.2584) < 0.005
