"""Neural-network controllers: readers, IBP/CROWN soundness and tightness, control sets, training."""

import csv

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import rovercore as rc
from rovercore.bounds import nn
from rovercore.controllers import MLPController


def random_net(seed, sizes, act, periodic=(), **kw):
    rng = np.random.default_rng(seed)
    ws = [(rng.standard_normal((sizes[i + 1], sizes[i])) / np.sqrt(sizes[i]), 0.3 * rng.standard_normal(sizes[i + 1]))
          for i in range(len(sizes) - 1)]
    n = sizes[0] - len(periodic)
    return MLPController(ws, tuple([act] * (len(sizes) - 2) + ["identity"]), n, tuple(periodic), **kw)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["relu", "leaky_relu", "tanh", "sigmoid"]), st.booleans(),
       st.floats(0.01, 2.0))
def test_sampled_outputs_lie_within_ibp_and_crown(seed, act, periodic, width):
    rng = np.random.default_rng(seed)
    net = random_net(seed, [4 if periodic else 3, 12, 10, 2], act, (2,) if periodic else (),
                     in_mean=rng.uniform(-0.5, 0.5, 4 if periodic else 3), out_scale=[1.5, -0.7], out_offset=[0.1, 0.0])
    lo = rng.uniform(-2, 2, (16, 3)).astype(np.float32)
    hi = lo + rng.uniform(0, width, (16, 3)).astype(np.float32)
    il, iu = (np.asarray(v) for v in nn.ibp(net, lo, hi))
    cl, cu = (np.asarray(v) for v in nn.crown(net, lo, hi))
    kl, ku = (np.asarray(v) for v in nn.crown_ibp(net, lo, hi))
    x = lo[:, None] + (hi - lo)[:, None] * rng.uniform(0, 1, (16, 500, 3))
    x[:, :8] = lo[:, None] + (hi - lo)[:, None] * rng.integers(0, 2, (16, 8, 3))  # corners too
    y = np.asarray(net(x))
    for l, u in ((il, iu), (cl, cu), (kl, ku)):
        assert np.all(y >= l[:, None]) and np.all(y <= u[:, None])
    if act in ("relu", "leaky_relu"):
        assert np.all(cl >= il - 1e-6) and np.all(cu <= iu + 1e-6)  # CROWN never looser than IBP


def numpy_crown(net, lo, hi, intermediate="crown"):
    """An independent, straightforward CROWN for one box (ReLU net, no embedding);
    intermediate="ibp" gives CROWN-IBP (IBP for hidden layers, CROWN for the output)."""
    Ws = [np.asarray(W, np.float64) for W, _ in net.weights]
    bs = [np.asarray(b, np.float64) for _, b in net.weights]
    mean, std = np.asarray(net.in_mean, np.float64), np.asarray(net.in_std, np.float64)
    zl, zu = (lo - mean) / std, (hi - mean) / std
    pre_l, pre_u, relax = [], [], []

    def ibp_next(k):
        al, au = np.maximum(pre_l[-1], 0), np.maximum(pre_u[-1], 0)
        c, r = (al + au) / 2, (au - al) / 2
        return Ws[k] @ c + bs[k] - np.abs(Ws[k]) @ r, Ws[k] @ c + bs[k] + np.abs(Ws[k]) @ r

    for k in range(len(Ws)):
        if k == 0:
            c, r = (zl + zu) / 2, (zu - zl) / 2
            l, u = Ws[0] @ c + bs[0] - np.abs(Ws[0]) @ r, Ws[0] @ c + bs[0] + np.abs(Ws[0]) @ r
        elif intermediate == "ibp" and k < len(Ws) - 1:
            l, u = ibp_next(k)
        else:
            out = []
            for sign in (1, -1):
                lam, bias = sign * Ws[k], sign * bs[k]
                for j in range(k - 1, -1, -1):
                    al, au, bu = relax[j]
                    lp, ln = np.maximum(lam, 0), np.minimum(lam, 0)
                    eff = lp * al + ln * au
                    bias = bias + ln @ bu + eff @ bs[j]
                    lam = eff @ Ws[j]
                c, r = (zl + zu) / 2, (zu - zl) / 2
                out.append(sign * (lam @ c - np.abs(lam) @ r + bias))
            il, iu = ibp_next(k)
            l, u = np.maximum(out[0], il), np.minimum(out[1], iu)
        pre_l.append(l)
        pre_u.append(u)
        cross = (l < 0) & (u > 0)
        au = np.where(l >= 0, 1.0, np.where(u <= 0, 0.0, u / np.where(cross, u - l, 1)))
        bu = np.where(cross, -au * l, 0.0)
        al = np.where(l >= 0, 1.0, np.where(u <= 0, 0.0, (u > -l).astype(float)))
        relax.append((al, au, bu))
    return pre_l[-1], pre_u[-1]


def test_crown_equals_an_independent_numpy_implementation():
    net = random_net(3, [3, 20, 20, 1], "relu", in_mean=[0.2, -0.1, 0.0], in_std=[2.0, 1.0, 0.5])
    rng = np.random.default_rng(0)
    lo = rng.uniform(-1, 1, (40, 3)).astype(np.float32)
    hi = lo + rng.uniform(0, 0.8, (40, 3)).astype(np.float32)
    cl, cu = (np.asarray(v)[:, 0] for v in nn.crown(net, lo, hi))
    kl, ku = (np.asarray(v)[:, 0] for v in nn.crown_ibp(net, lo, hi))
    for b in range(40):
        l, u = numpy_crown(net, lo[b].astype(np.float64), hi[b].astype(np.float64))
        assert cl[b] == pytest.approx(l[0], abs=1e-4) and cu[b] == pytest.approx(u[0], abs=1e-4)
        l, u = numpy_crown(net, lo[b].astype(np.float64), hi[b].astype(np.float64), intermediate="ibp")
        assert kl[b] == pytest.approx(l[0], abs=1e-4) and ku[b] == pytest.approx(u[0], abs=1e-4)


def test_nnet_reader_on_real_tinytaxinet(shared_dir):
    net = MLPController.from_nnet(shared_dir / "data" / "taxinet" / "TinyTaxiNet.nnet")
    assert net.shapes == [128, 16, 8, 8, 2]
    rows = list(csv.DictReader(open(shared_dir / "data" / "taxinet" / "tinytaxinet_io_samples.csv")))
    X = np.array([[float(r[f"x{i}"]) for i in range(128)] for r in rows])
    Y = np.array([[float(r["cte_pred_m"]), float(r["he_pred_deg"])] for r in rows])
    assert np.abs(np.asarray(net(X)) - Y).max() < 1e-4
    # bounds on a real network: a small box around a real image contains the prediction
    lo, hi = X - 0.01, X + 0.01
    cl, cu = nn.crown(net, lo, hi)
    assert np.all(np.asarray(cl) <= Y + 1e-4) and np.all(Y - 1e-4 <= np.asarray(cu))


def test_onnx_round_trip_and_own_format(tmp_path):
    net = random_net(5, [4, 16, 16, 1], "tanh", (2,), in_mean=[0.1, 0.2, 0.0, 0.0], in_std=[2.0, 1.0, 1.0, 1.0],
                     out_scale=[0.5], out_offset=[0.1], u_lo=[-1.0], u_hi=[1.0])
    x = np.random.default_rng(0).uniform(-3, 3, (64, 3)).astype(np.float32)
    back = MLPController.from_onnx(net.to_onnx(tmp_path / "net.onnx"))
    np.testing.assert_allclose(np.asarray(back(x)), np.asarray(net(x)), atol=1e-5)
    assert back.periodic_inputs == (2,)
    own = MLPController.load(net.save(tmp_path / "net.npz"))
    np.testing.assert_allclose(np.asarray(own(x)), np.asarray(net(x)), atol=1e-6)


def test_onnx_matlab_shapes_matmul_add_and_unsupported_op(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(1)
    W0, b0, W1 = rng.standard_normal((3, 8)), rng.standard_normal(8), rng.standard_normal((8, 1))
    init = [numpy_helper.from_array(a.astype(np.float32), n) for a, n in
            [(W0, "W0"), (b0, "b0"), (W1, "W1"), (np.array([0.5, 0.5, 0.5]), "mu"), (np.array([2.0, 2, 2]), "sd")]]

    def model(ops):
        nodes = [helper.make_node("Flatten", ["x"], ["f"]), helper.make_node("Sub", ["f", "mu"], ["s"]),
                 helper.make_node("Div", ["s", "sd"], ["z"]), helper.make_node("MatMul", ["z", "W0"], ["h"]),
                 helper.make_node("Add", ["h", "b0"], ["hb"]), helper.make_node(ops, ["hb"], ["a"], name="act0"),
                 helper.make_node("MatMul", ["a", "W1"], ["y"])]
        g = helper.make_graph(nodes, "m", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 1, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1])], init)
        path = tmp_path / f"{ops}.onnx"
        onnx.save(helper.make_model(g), path)
        return path

    net = MLPController.from_onnx(model("Relu"))
    x = rng.uniform(-1, 1, (10, 3))
    ref = np.maximum(((x - 0.5) / 2) @ W0 + b0, 0) @ W1
    np.testing.assert_allclose(np.asarray(net(x)), ref, atol=1e-5)
    with pytest.raises(ValueError, match="unsupported ONNX op 'Softplus' in node 'act0'"):
        MLPController.from_onnx(model("Softplus"))


def test_torch_sequential_when_installed():
    torch = pytest.importorskip("torch")
    seq = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.LeakyReLU(0.1), torch.nn.Linear(8, 2), torch.nn.Tanh())
    net = MLPController.from_torch(seq)
    x = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(net(x)), seq(torch.from_numpy(x)).detach().numpy(), atol=1e-5)


def test_nn_control_set_contains_sampled_outputs_and_beats_one_call_per_box():
    net = random_net(7, [4, 32, 32, 1], "relu", (2,), u_lo=[-1.0], u_hi=[1.0])
    g = rc.Grid([0, -5, -np.pi], [20, 5, np.pi], [41, 41, 32], periodic_dims=2)
    err = rc.GrowingBoxError([0.1, 0.1, 0.02])
    times = np.linspace(0, 5, 4)
    cs = rc.control_set(net, err, g, times, progress=False)
    rng = np.random.default_rng(0)
    x = g.states().reshape(-1, 3)
    for k, t in enumerate(times):
        eb = np.asarray(err(t))
        for _ in range(3):
            u = np.asarray(net(x + rng.uniform(-1, 1, x.shape) * eb))[:, 0].reshape(g.shape)
            assert np.all(u >= np.asarray(cs.lo[k, ..., 0])) and np.all(u <= np.asarray(cs.hi[k, ..., 0]))
    box = rc.control_set(net.with_bounds(method="box"), err, g, times[-1:], progress=False)
    w_cells = float(np.mean(np.asarray(cs.hi[-1] - cs.lo[-1])))
    w_box = float(np.mean(np.asarray(box.hi[0] - box.lo[0])))
    assert w_cells < w_box


def test_split_cells_are_sound_and_tighter():
    from rovercore.bounds.nn_control_set import auto_subdivision, covered_fraction

    # theta is a raw input here (no sin/cos): the cells must not wrap round the periodic
    # grid axis, or estimates just below -pi would be bounded by cells just below +pi
    net = random_net(3, [3, 32, 32, 1], "relu", u_lo=[-1.0], u_hi=[1.0])
    g = rc.Grid([0, -5, -np.pi], [20, 5, np.pi], [21, 21, 16], periodic_dims=2)
    err = rc.BoxError([0.5, 0.5, 0.1])
    whole = rc.control_set(net, err, g, progress=False)
    split = rc.control_set(net.with_bounds(cell_subdivision=(2, 3, 2)), err, g, progress=False)
    auto = rc.control_set(net.with_bounds(cell_subdivision="auto"), err, g, progress=False)
    rng = np.random.default_rng(0)
    x = g.states().reshape(-1, 3)
    for cs in (split, auto):
        for _ in range(5):
            u = np.asarray(net(x + rng.uniform(-1, 1, x.shape) * np.array([0.5, 0.5, 0.1])))[:, 0].reshape(g.shape)
            assert np.all(u >= np.asarray(cs.lo[0, ..., 0]) - 1e-6) and np.all(u <= np.asarray(cs.hi[0, ..., 0]) + 1e-6)
    # finer cells inside the same touched region: never looser, here strictly tighter on average
    w = lambda cs: np.asarray(cs.hi - cs.lo)
    assert np.all(w(split) <= w(whole) + 1e-5) and w(split).mean() < 0.95 * w(whole).mean()
    s = auto_subdivision(g, np.array([[0.5, 0.5, 0.1]]))
    assert np.prod(s) <= 12 and "split" in auto.method
    for k in range(3):  # the chosen split never covers more than the whole cells
        assert covered_fraction([0.5, 0.5, 0.1][k], g.spacing[k] / s[k]) <= covered_fraction([0.5, 0.5, 0.1][k],
                                                                                            g.spacing[k]) + 1e-12
    with pytest.raises(ValueError, match="cell_subdivision"):
        net.with_bounds(cell_subdivision=0)


def test_imitation_training_is_deterministic_and_fits():
    from rovercore.controllers.training import fit_mlp

    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, -np.pi], [1, 1, np.pi], (3000, 3))
    Y = np.clip(np.sin(X[:, 2]) - 0.5 * X[:, 0], -1, 1)
    a, ra = fit_mlp(X, Y, hidden=(32, 32), periodic_inputs=(2,), epochs=40, batch_size=256, progress=False)
    b, rb = fit_mlp(X, Y, hidden=(32, 32), periodic_inputs=(2,), epochs=40, batch_size=256, progress=False)
    assert ra.val_mse == rb.val_mse and np.allclose(np.asarray(a(X[:5])), np.asarray(b(X[:5])))
    assert ra.val_mse < 0.1 * np.var(Y)


def test_dagger_adds_the_students_states_and_fits_them():
    """The first fit sees x in [0, 1] only; the student's 'closed loop' visits [1, 2]:
    after a DAgger round the fit there is far better, and the data grew by what was visited."""
    from rovercore.controllers.training import dagger, fit_mlp

    expert = lambda S: np.sin(4 * np.asarray(S)[:, :1])
    X = np.linspace(0, 1, 400)[:, None]
    far = np.linspace(1, 2, 300)[:, None]
    visited = []

    def visit(student, r):
        visited.append(student)
        return far

    kw = dict(hidden=(32, 32), batch_size=128, learning_rate=3e-3, progress=False)
    first, _ = fit_mlp(X, expert(X), epochs=60, **kw)
    net, rep = dagger(expert, X, expert(X), visit, rounds=1, round_epochs=80, epochs=60, **kw)
    assert len(rep["rounds"]) == 1 and rep["rounds"][0]["added_states"] == len(far)
    assert rep["rounds"][0]["n_train"] + rep["rounds"][0]["n_val"] == len(X) + len(far)
    # the round started from the first fit (same normalisation), not from scratch
    assert np.allclose(np.asarray(visited[0].in_mean), np.asarray(net.in_mean))
    assert np.allclose(np.asarray(visited[0](X[:5])), np.asarray(first(X[:5])), atol=1e-5)
    err = lambda c: float(np.mean((np.asarray(c(far)) - expert(far)) ** 2))
    assert err(net) < 0.2 * err(first)
    with pytest.raises(ValueError, match="init maps"):
        fit_mlp(np.zeros((10, 2)), np.zeros(10), epochs=1, init=first, progress=False)


def test_bad_boxes_raise():
    net = random_net(0, [3, 4, 1], "relu")
    with pytest.raises(ValueError, match="lo > hi"):
        nn.crown(net, np.ones((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="boxes must be"):
        nn.ibp(net, np.zeros((1, 2)), np.zeros((1, 2)))


def test_crown_agrees_with_auto_lirpa_when_present():
    from rovercore.bounds import lirpa

    if not lirpa.available():
        pytest.skip("auto_LiRPA is not installed (its PyPI release needs torch < 1.13)")
    net = random_net(2, [3, 16, 16, 1], "relu")
    rng = np.random.default_rng(0)
    lo = rng.uniform(-1, 1, (20, 3)).astype(np.float32)
    hi = lo + 0.3
    ours = nn.crown(net, lo, hi)
    theirs = lirpa.crown_auto_lirpa(net, lo, hi)
    # ours intersects with IBP, so it is never looser; on most boxes the two agree
    assert np.all(np.asarray(ours[0]) >= np.asarray(theirs[0]) - 1e-4)
    assert np.all(np.asarray(ours[1]) <= np.asarray(theirs[1]) + 1e-4)


def test_verify_with_a_network_is_sound_and_gives_counterexamples():
    from rovercore import falsify

    # a ReLU net computing u = -x exactly: -relu(x) + relu(-x)
    net = MLPController([(np.array([[1.0], [-1.0]]), np.zeros(2)), (np.array([[-1.0, 1.0]]), np.zeros(1))],
                        ("relu", "identity"), 1)
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    g = rc.Grid([-3], [3], [601])
    fail = lambda x: 1.0 - jnp.abs(x[0])
    ver = rc.verify(dyn, net, rc.BoxError([1.5]), g, fail, 1.0, progress=False)
    assert not ver.exact and "CROWN" in ver.description["method"]
    from test_closed_forms import scalar_loop_exact

    v = np.asarray(ver.value.values[-1])
    exact = scalar_loop_exact(g.axes[0], 1.0)
    assert np.all(v <= exact + 0.01)  # conservative: never above the true value (up to the grid error)
    assert np.abs(v - exact).max() < 0.05
    states = g.states()[::20]
    adv = falsify.adversarial(dyn, net, rc.BoxError([1.5]), fail, states, 1.0, iterations=30, progress=False)
    assert falsify.soundness_report(ver, adv)["falsified_outside_brt"] == 0
    ce = ver.counterexample(np.array([0.6]))
    assert ce is not None and ce.collided and "search" in ce.policy
