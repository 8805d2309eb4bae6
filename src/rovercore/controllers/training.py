"""Imitation training: fit an MLPController to a tabulated controller (e.g. an MPC table).

Seeded and deterministic (JAX PRNG, fixed shuffles), minibatch Adam (optax), early
stopping on a held-out split, a progress bar, and a report of train/validation MSE.
``dagger`` adds the states the student itself visits, labelled by the expert, round by
round (Ross et al. 2011): a fit to the expert's table alone averages the expert's sharp
left/right decisions in front of obstacles into "straight on", and its closed loop then
drifts into states the table fit never weighted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .mlp import MLPController, activate

__all__ = ["fit_mlp", "dagger", "TrainingReport"]


@dataclass(frozen=True)
class TrainingReport:
    """What a fit did: mean squared errors (control units squared) on the training and
    validation sets, epochs run and the best one, wall time (s) and the set sizes."""

    train_mse: float
    val_mse: float
    epochs: int
    best_epoch: int
    seconds: float
    n_train: int
    n_val: int

    def to_dict(self) -> dict:
        """The report's fields as a dict."""
        return dict(self.__dict__)


def fit_mlp(inputs, targets, *, hidden=(128, 128), activation: str = "relu", periodic_inputs=(),
            epochs: int = 200, batch_size: int = 1024, learning_rate: float = 1e-3, val_fraction: float = 0.1,
            patience: int = 20, seed: int = 0, u_lo=None, u_hi=None, progress: bool = True,
            name: str = "imitation mlp", schedule: str = "constant",
            init: MLPController | None = None) -> tuple[MLPController, TrainingReport]:
    """Fit u = MLP(x) to (inputs (N, n), targets (N, m)) by MSE.

    Inputs are embedded (sin/cos of ``periodic_inputs``) and normalised by the training
    mean/std; targets are standardised, and the output layer undoes it. ``init``: continue
    from this controller (its layers, activations, periodic inputs and normalisation are
    kept; ``hidden``, ``activation`` and ``periodic_inputs`` are then ignored). ``schedule``:
    "constant" learning rate or "cosine" decay to 1 % over ``epochs``. Each epoch's full
    minibatches run as one compiled scan (per-step dispatch dominated small nets). Returns the
    controller (clamped to [u_lo, u_hi] if given) and a TrainingReport.
    """
    X = np.asarray(inputs, np.float32)
    Y = np.asarray(targets, np.float32)
    if Y.ndim == 1:
        Y = Y[:, None]
    if X.ndim != 2 or Y.shape[0] != X.shape[0]:
        raise ValueError(f"inputs must be (N, n) and targets (N, m), got {X.shape} and {Y.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
        raise ValueError("training data contain non-finite values")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    n, m = X.shape[1], Y.shape[1]
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(X))
    n_val = max(1, int(round(val_fraction * len(X))))
    val, tr = perm[:n_val], perm[n_val:]

    if init is not None:
        if init.n_inputs != n or init.m != m:
            raise ValueError(f"init maps {init.n_inputs} inputs to {init.m} outputs; the data have {n} and {m}")
        periodic_inputs = init.periodic_inputs
    shell = MLPController([(np.zeros((m, n + len(periodic_inputs))), np.zeros(m))], ("identity",), n,
                          tuple(periodic_inputs))
    F = np.asarray(shell.embed(jnp.asarray(X)))
    if init is None:
        f_mean, f_std = F[tr].mean(0), F[tr].std(0) + 1e-6
        y_mean, y_std = Y[tr].mean(0), Y[tr].std(0) + 1e-6
    else:
        f_mean, f_std = np.asarray(init.in_mean), np.asarray(init.in_std)
        y_mean, y_std = np.asarray(init.out_offset), np.asarray(init.out_scale)
    Fn = jnp.asarray((F - f_mean) / f_std)
    Yn = jnp.asarray((Y - y_mean) / y_std)

    if init is None:
        sizes = [F.shape[1], *hidden, m]
        key = jax.random.PRNGKey(seed)
        params = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            key, sub = jax.random.split(key)
            params.append((jax.random.normal(sub, (b, a)) * jnp.sqrt(2.0 / a), jnp.zeros(b)))
        acts = tuple([activation] * len(hidden) + ["identity"])
    else:
        params = [(jnp.asarray(W), jnp.asarray(b)) for W, b in init.weights]
        acts = tuple(init.activations)

    def forward(p, z):
        for (W, b), a in zip(p, acts):
            z = activate(a, z @ W.T + b)
        return z

    loss = lambda p, z, y: jnp.mean(jnp.square(forward(p, z) - y))
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"schedule must be 'constant' or 'cosine', got {schedule!r}")
    steps_per_epoch = -(-len(tr) // batch_size)
    lr = learning_rate if schedule == "constant" else optax.cosine_decay_schedule(
        learning_rate, max(1, epochs * steps_per_epoch), alpha=0.01)
    opt = optax.adam(lr)
    state = opt.init(params)

    def _step(p, s, z, y):
        l, g = jax.value_and_grad(loss)(p, z, y)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s, l

    step = jax.jit(_step)

    # the data are arguments: closed over, they would be constants of the program (the whole data set
    # compiled into it, and into every entry of the on-disk compilation cache)
    @jax.jit
    def epoch_scan(p, s, Fn, Yn, batches):
        def body(c, idx):
            p, s, _ = _step(*c, Fn[idx], Yn[idx])
            return (p, s), None

        (p, s), _ = jax.lax.scan(body, (p, s), batches)
        return p, s

    eval_loss = jax.jit(loss)

    t0 = time.perf_counter()
    best, best_params, best_epoch, bad = np.inf, params, 0, 0
    tr_idx = np.asarray(tr)
    bar = tqdm(range(epochs), desc="imitation training", delay=2.0, leave=False, disable=not progress)
    epoch = 0
    for epoch in bar:
        order = tr_idx[np.random.default_rng(seed + 1 + epoch).permutation(len(tr_idx))]
        full = len(order) // batch_size * batch_size
        if full:
            params, state = epoch_scan(params, state, Fn, Yn, jnp.asarray(order[:full].reshape(-1, batch_size)))
        if full < len(order):  # the last, partial minibatch
            idx = order[full:]
            params, state, _ = step(params, state, Fn[idx], Yn[idx])
        v = float(eval_loss(params, Fn[val], Yn[val]))
        bar.set_postfix(val_mse=f"{v * float(np.mean(y_std ** 2)):.4g}")
        if v < best - 1e-7:
            best, best_params, best_epoch, bad = v, params, epoch, 0
        else:
            bad += 1
            if bad >= patience:
                break
    bar.close()
    weights = [(np.asarray(W), np.asarray(b)) for W, b in best_params]
    ctrl = MLPController(weights, acts, n, tuple(periodic_inputs), in_mean=f_mean, in_std=f_std,
                         out_scale=y_std, out_offset=y_mean, u_lo=u_lo, u_hi=u_hi, name=name)
    pred = np.asarray(MLPController(weights, acts, n, tuple(periodic_inputs), in_mean=f_mean, in_std=f_std,
                                    out_scale=y_std, out_offset=y_mean, name=name)(jnp.asarray(X)))
    rep = TrainingReport(float(np.mean((pred[tr] - Y[tr]) ** 2)), float(np.mean((pred[val] - Y[val]) ** 2)),
                         epoch + 1, best_epoch + 1, time.perf_counter() - t0, len(tr), len(val))
    return ctrl, rep


def dagger(expert, X, Y, visit, *, rounds: int = 3, round_epochs: int = 10, seed: int = 0, progress: bool = True,
           **fit_kwargs) -> tuple[MLPController, dict]:
    """DAgger: fit to (X (N, n), Y (N, m)), then ``rounds`` times add the states the
    student visits, labelled by the expert, and continue training on everything.

    ``expert``: states (K, n) -> controls (K, m) (the imitated controller, e.g. the
    table's interpolant). ``visit``: (student, round) -> states (K, n) the student's own
    closed loop reaches (the caller keeps them inside the expert's domain). The first
    fit uses ``fit_kwargs`` (epochs included); each round continues from the current
    student for ``round_epochs`` epochs. Returns the student and a report: the first fit's and
    each round's TrainingReport as dicts, the number of states added, and the last
    round's train/validation MSE (on the aggregated data) at the top level.
    """
    if rounds < 0:
        raise ValueError(f"rounds must be >= 0, got {rounds}")
    X = np.asarray(X, np.float32)
    Y = np.asarray(Y, np.float32).reshape(len(X), -1)
    net, rep = fit_mlp(X, Y, seed=seed, progress=progress, **fit_kwargs)
    report = {"initial": rep.to_dict(), "rounds": []}
    kw = {k: v for k, v in fit_kwargs.items() if k not in ("epochs", "hidden", "activation", "periodic_inputs")}
    for r in range(rounds):
        S = np.asarray(visit(net, r), np.float32).reshape(-1, X.shape[1])
        if not np.all(np.isfinite(S)):
            raise ValueError("visit() returned non-finite states: drop the rollouts that left the domain")
        L = np.asarray(expert(S), np.float32).reshape(len(S), -1)
        X, Y = np.concatenate([X, S]), np.concatenate([Y, L])
        net, rep = fit_mlp(X, Y, epochs=round_epochs, seed=seed + 1 + r, progress=progress, init=net, **kw)
        report["rounds"].append({**rep.to_dict(), "added_states": int(len(S))})
    report.update(rep.to_dict())
    return net, report
