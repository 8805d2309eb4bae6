"""Falsifiers: search for error signals that drive the closed loop into failure.

They give the other side of the answer: a state falsified here is proven unsafe (a
concrete, admissible signal drives the loop into {l <= 0}), so the true BRT contains it;
the BRT of verify() must then contain it too (soundness).

The loop they simulate is the one verify() analyses (docs/concepts/closed_loop.md):
e_k and d_k held over pieces [t_k, t_{k+1}) of length dt (``dynamics.piece_schedule``: the
last piece ends at the horizon exactly), |e_k| within ``dynamics.admissible_bounds`` (the
bound at every instant of the piece), u = clip(pi(x + e_k)) re-evaluated at every RK4
stage and f0, G, Gd read at the stages' forward times (``dynamics.loop_step``, one step
per piece, float32). l is checked at the piece ends; min l <= 0 is a candidate, and a
candidate is falsified only when ``replay`` (``rovercore.replay``: float64 RK4 with many
substeps, an error estimate from two resolutions, admissibility on a dense sampling of
each piece) confirms min l <= -margin. Every falsifier confirms its candidates
(``Falsification.confirmed``).

* ``monte_carlo``: N rollouts per state with e (and d, where the dynamics has Gd) drawn
  uniformly in their boxes on every piece; running minima are reported at N = 10, 100, ...
  A registered kernel backend (``backends``: ``register_kernel``, ``choose_kernel``) may
  run the rollouts instead of JAX (same random stream, chosen samples replayed here).
* ``adversarial``: projected-gradient descent on a soft minimum of l along the
  rollout over the whole error (and disturbance) signal, from several random starts.
* ``value_guided``: the worst-case policy of the value function (``rollout`` policy
  "worst": the controller's worst case in the error box, d = worst_disturbance) from many
  states at once.
* ``in_batches``: ``monte_carlo`` or ``adversarial`` over batches of states as units of
  ``rovercore.parallel.run_units``; ``soundness_report`` compares a BRT with a falsifier.

A state-dependent bound ebar(x, t) (``rovercore.state_error``, x the true state): every
falsifier draws its errors inside ebar(x(t), t) along its own trajectory (a direction w_k in
[-1, 1]^n times the size ``dynamics.held_error`` gives: ebar at the piece's start, its
predicted end and midpoint, times ``dynamics.STATE_BOUND_SHRINK``), and the replay confirms
a witness only if each held e_k stays inside ebar at every substep of its own float64
trajectory. ``controller_period`` Δ (s) on every falsifier: the sampled-data loop (the
controller samples x_hat = x(t_k) + e_k at t_k = k Δ and holds u; ``dynamics.zoh_step``),
replayed in the same loop; ``value_guided`` and ``soundness_report`` take it from the
verification (``problem["controller_period"]``). Both modes run on JAX (kernels refuse them).

All return a ``Falsification``: the lowest l found per state, the signals that achieved it
and the replay's verdict.
"""

from ..replay import REPLAY_MARGIN as REPLAY_MARGIN
from ..replay import Replay as Replay
from ..replay import replay as replay
from .adversarial import adversarial as adversarial
from .backends import MonteCarloKernel as MonteCarloKernel
from .backends import choose_kernel as choose_kernel
from .backends import register_kernel as register_kernel
from .backends import registered_kernels as registered_kernels
from .batches import in_batches as in_batches
from .monte_carlo import monte_carlo as monte_carlo
from .report import soundness_report as soundness_report
from .result import Falsification as Falsification
from .result import best_of as best_of
from .simulate import simulate as simulate
from .simulate import trajectories as trajectories
from .value_guided import value_guided as value_guided

__all__ = ["Falsification", "Replay", "monte_carlo", "adversarial", "value_guided", "in_batches",
           "soundness_report", "simulate", "trajectories", "replay", "best_of", "REPLAY_MARGIN",
           "MonteCarloKernel", "register_kernel", "registered_kernels", "choose_kernel"]
