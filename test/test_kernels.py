"""The compiled (numba) backend against the numpy reference path, and backend selection."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cq2l_ros.bench import random_batch
from cq2l_ros.checkpoint import GreedyPolicy
from cq2l_ros.envs import ENVS
from cq2l_ros.learners import Learner, default_learning_rates, make_config
from cq2l_ros.qfunctions import QuantumEnsemble, QuantumQ
from cq2l_ros.quantum import ReuploadingCircuit
from cq2l_ros.quantum import backend as backend_module

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from make_reference_updates import BATCH, CASES, reference_learner  # noqa: E402

pytest.importorskip("numba")

#: Circuits: the three environments' and sizes 1..8 qubits.
CIRCUITS = [(e.n_qubits, e.n_layers, [list(o) for o in e.observables]) for e in ENVS.values()] + [
    (1, 3, [[0]]), (2, 2, [[0, 1], [1]]), (3, 2, [[0, 2], [1]]), (5, 2, [[4], [0, 3]]), (7, 1, [[6]]),
    (8, 2, [[0, 7], [3]]),
]


def pair(n, layers, observables, **kwargs):
    return tuple(ReuploadingCircuit(n, layers, observables, backend=b, **kwargs) for b in ("numpy", "numba"))


@pytest.mark.parametrize("n, layers, observables", CIRCUITS)
def test_compiled_forward_and_gradients_equal_numpy(n, layers, observables):
    rng = np.random.default_rng(n)
    reference, compiled = pair(n, layers, observables)
    var = rng.uniform(-np.pi, np.pi, size=(layers + 1, n, 3))
    enc = rng.uniform(-3, 3, size=(6, layers, n))
    weights = rng.normal(size=(6, len(observables)))
    want, want_cache = reference.forward(var, enc, keep=True)
    got, got_cache = compiled.forward(var, enc, keep=True)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    for g, w in zip(compiled.backward(got_cache, weights), reference.backward(want_cache, weights)):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)


def test_compiled_without_entangler_equals_numpy():
    rng = np.random.default_rng(9)
    reference, compiled = pair(3, 2, [[0], [1, 2]], entangle=False)
    var, enc = rng.uniform(-3, 3, size=(3, 3, 3)), rng.uniform(-3, 3, size=(4, 2, 3))
    np.testing.assert_allclose(compiled.forward(var, enc)[0], reference.forward(var, enc)[0], atol=1e-12)


def test_rows_of_several_networks_in_one_pass_and_backward_over_the_leading_rows():
    rng = np.random.default_rng(2)
    reference, compiled = pair(4, 3, [[0, 1], [2, 3]])
    var = rng.uniform(-3, 3, size=(2, 4, 4, 3))
    enc = rng.uniform(-3, 3, size=(7, 3, 4))
    net = np.array([0, 0, 0, 1, 0, 1, 1], dtype=np.int64)
    got, cache = compiled.forward_rows(var, net, enc, keep=True)
    for k in (0, 1):
        np.testing.assert_allclose(got[net == k], reference.forward(var[k], enc[net == k])[0], atol=1e-12)
    weights = rng.normal(size=(3, 2))
    _, ref_cache = reference.forward(var[0], enc[:3], keep=True)
    for g, w in zip(compiled.backward(cache, weights), reference.backward(ref_cache, weights)):
        np.testing.assert_allclose(g, w, atol=1e-12)


@pytest.mark.parametrize("encoding", ["linear", "arctan"])
@pytest.mark.parametrize("env_id", list(ENVS))
def test_quantum_q_passes_of_an_update_equal_numpy(env_id, encoding):
    spec = ENVS[env_id]
    nets = {b: [QuantumQ(spec.n_qubits, spec.n_layers, [list(o) for o in spec.observables], encoding, seed=s,
                         backend=b) for s in (1, 2)] for b in ("numpy", "numba")}
    rng = np.random.default_rng(4)
    for net in nets["numpy"]:
        net.params["lam"] = rng.uniform(0.5, 2, size=net.params["lam"].shape)
        net.params["nu"] = rng.uniform(0.5, 2, size=net.params["nu"].shape)
    for k in range(2):
        nets["numba"][k].set_params(nets["numpy"][k].params)
    obs, next_obs = rng.normal(size=(5, spec.obs_dim)), rng.normal(size=(5, spec.obs_dim))
    dq = rng.normal(size=(5, spec.n_actions))
    want, got = nets["numpy"][0].forward_update(obs, next_obs, nets["numpy"][1]), \
        nets["numba"][0].forward_update(obs, next_obs, nets["numba"][1])
    for g, w in zip(got[:3], want[:3]):
        np.testing.assert_allclose(g, w, atol=1e-12)
    grads_want, grads_got = want[3](dq), got[3](dq)
    assert set(grads_got) == set(grads_want) == {"lam", "phi", "nu"}
    for name in grads_want:
        np.testing.assert_allclose(grads_got[name], grads_want[name], atol=1e-12, err_msg=name)
    # The plain forward/backward of the compiled Q-function, inputs included.
    _, cache_w = nets["numpy"][0].forward(obs, keep=True)
    _, cache_g = nets["numba"][0].forward(obs, keep=True)
    plain_w = nets["numpy"][0].backward(cache_w, dq, wrt_inputs=True)
    plain_g = nets["numba"][0].backward(cache_g, dq, wrt_inputs=True)
    for name in plain_w:
        np.testing.assert_allclose(plain_g[name], plain_w[name], atol=1e-12, err_msg=name)
        if name != "obs":
            np.testing.assert_allclose(grads_want[name], plain_w[name], atol=1e-12, err_msg=name)


@pytest.mark.parametrize("encoding", ["linear", "arctan"])
@pytest.mark.parametrize("env_id", list(ENVS))
def test_served_ensemble_equals_numpy(env_id, encoding):
    rng = np.random.default_rng(6)
    members = {}
    for b in ("numpy", "numba"):
        members[b] = [QuantumQ.for_env(env_id, encoding=encoding, seed=s, backend=b) for s in (3, 4)]
    for m_np, m_nb in zip(members["numpy"], members["numba"]):
        m_np.params["lam"] = rng.uniform(0.5, 2, size=m_np.params["lam"].shape)
        m_np.params["nu"] = rng.uniform(0.5, 2, size=m_np.params["nu"].shape)
        m_nb.set_params(m_np.params)
    reference, compiled = QuantumEnsemble(members["numpy"]), QuantumEnsemble(members["numba"])
    for _ in range(3):
        obs = rng.normal(size=ENVS[env_id].obs_dim)
        want = np.mean([m.q_values(obs) for m in members["numpy"]], axis=0)
        np.testing.assert_allclose(reference.q_values(obs), want, atol=1e-12)
        np.testing.assert_allclose(compiled.q_values(obs), want, atol=1e-12)


def _learner(backend, monkeypatch, *case, **kwargs):
    monkeypatch.setenv(backend_module.BACKEND_VARIABLE, backend)
    learner = reference_learner(*case, **kwargs)
    assert all(q.circuit.backend == backend for q in learner.networks.values())
    return learner


def _params(learner):
    return {name: {key: value.copy() for key, value in q.params.items()} for name, q in learner.networks.items()}


#: Unit roundoff of float64: every IEEE operation is exact to a relative ``u``.
UNIT_ROUNDOFF = 2.0**-53
#: Head room of the tolerance over the measured propagation (one draw of signs, gradient scale
#: taken as the largest element rather than each element's terms).
HEADROOM = 10.0


def rounding_operations(env_id: str, batch: int = BATCH) -> int:
    """Longest chain of roundings behind one gradient element, numpy path (the compiled one is
    shorter): per layer, forward a Kronecker product of n factors and two N-term inner
    products (the layer's matrix and the CZ ring's), backward the same again and the B-row sum
    of the couplings; then the N-term readout and the batch mean of the loss. A sum of k terms
    is exact to ``k u`` times the sum of the terms' magnitudes (the standard gamma_k bound),
    whatever order a CPU's BLAS kernel adds them in.
    """
    spec = ENVS[env_id]
    n, layers, dim = spec.n_qubits, spec.n_layers, 2**spec.n_qubits
    return 2 * layers * (n + 2 * dim) + layers * batch + dim + batch


def gradient_rounding(ops: int, seed: int):
    """Adds to every gradient element the worst rounding of ``ops`` operations, ``ops u`` times
    the gradient's scale (its largest element), with a random sign: what another CPU's kernels
    may change in one step's gradients.
    """
    rng = np.random.default_rng(seed)

    def change(grads):
        return {k: g + ops * UNIT_ROUNDOFF * np.max(np.abs(g)) * rng.choice((-1.0, 1.0), size=np.shape(g))
                for k, g in grads.items()}

    return change


def rounding_tolerances(case, monkeypatch):
    """Per parameter tensor, how far rounding may move it after the case's updates, and the
    numpy path's parameters themselves.

    Adam amplifies a gradient error e into a step error of about ``lr e / sqrt(v)`` (its step
    is the gradient's sign times lr wherever the gradient is small), and a parameter moved by
    rounding changes the next gradients in turn. Rather than bound that product loosely, the
    learner is run again with each step's gradients moved by ``gradient_rounding`` (the
    rounding bound of ``rounding_operations``): the parameters' displacement is the rounding
    bound carried through Adam and the updates that follow. Tolerance: ``HEADROOM`` times the
    largest displacement of each tensor over two draws of the signs. A parameter no update
    touched is compared to a few ulps.
    """
    ops = rounding_operations(case[0])
    exact = _params(_learner("numpy", monkeypatch, *case))
    moved = [_params(_learner("numpy", monkeypatch, *case, change_gradients=gradient_rounding(ops, seed)))
             for seed in (0, 1)]
    tolerances = {name: {key: HEADROOM * max(float(np.max(np.abs(m[name][key] - value))) for m in moved)
                         for key, value in tensors.items()} for name, tensors in exact.items()}
    return tolerances, exact


def exceeding(got, want, tolerances) -> dict[str, float]:
    """``{"network/key": largest |got - want| / allowed}`` of the tensors beyond their tolerance
    (allowed: the tolerance plus 4 ulps of the value).
    """
    out = {}
    for name, tensors in want.items():
        for key, value in tensors.items():
            value = np.asarray(value)
            allowed = tolerances[name][key] + 4 * UNIT_ROUNDOFF * np.abs(value)
            ratio = float(np.max(np.abs(np.asarray(got[name][key]) - value) / allowed))
            if ratio > 1:
                out[f"{name}/{key}"] = ratio
    return out


@pytest.mark.parametrize("case", CASES, ids="/".join)
def test_learner_updates_are_bit_identical_within_one_process(case, monkeypatch):
    # Bits are compared only here: the same code, CPU and BLAS twice give the same numbers.
    for backend in ("numpy", "numba"):
        first, second = (_params(_learner(backend, monkeypatch, *case)) for _ in range(2))
        for name, tensors in first.items():
            for key, value in tensors.items():
                assert np.array_equal(value, second[name][key]), (backend, name, key)


@pytest.mark.parametrize("case", CASES, ids="/".join)
def test_learner_updates_reproduce_the_stored_reference_to_rounding(case, monkeypatch):
    # The reference is the bits of one CPU's BLAS from before the compiled kernels existed:
    # the numpy path reproduces it, and the compiled path the numpy path, to rounding.
    stored = json.loads((ROOT / "test/data/reference_updates.json").read_text())["/".join(case)]
    tolerances, numpy_params = rounding_tolerances(case, monkeypatch)
    compiled = _params(_learner("numba", monkeypatch, *case))
    assert exceeding(numpy_params, stored, tolerances) == {}
    assert exceeding(compiled, numpy_params, tolerances) == {}
    assert exceeding(compiled, stored, tolerances) == {}


@pytest.mark.parametrize("case", CASES[::3], ids="/".join)
def test_the_rounding_tolerance_still_catches_a_changed_update(case, monkeypatch):
    # A learning rate changed by one part in a million, or RX and RY swapped in the rotation,
    # moves the parameters far beyond what rounding can. Measured: the reference (written on an
    # AVX-512 CPU) and the numpy path on an AMD EPYC without AVX-512 differ by at most 0.7 % of
    # the tolerance, the compiled and the numpy path by at most 5.4 %.
    from cq2l_ros.quantum import circuit

    stored = json.loads((ROOT / "test/data/reference_updates.json").read_text())["/".join(case)]
    tolerances, _ = rounding_tolerances(case, monkeypatch)
    for group in ("lam", "phi", "nu"):
        rates = {**default_learning_rates()}
        rates[group] *= 1 + 1e-6
        changed = exceeding(_params(_learner("numpy", monkeypatch, *case, learning_rates=rates)), stored, tolerances)
        assert max(changed.values(), default=0) > 10, (group, changed)  # measured: 665 to 8e6 times
    original = circuit.rotation_unitaries
    monkeypatch.setattr(circuit, "rotation_unitaries", lambda angles: original(angles[..., [1, 0, 2]]))
    assert max(exceeding(_params(_learner("numpy", monkeypatch, *case)), stored, tolerances).values()) > 1e6


def test_compiled_learner_stays_with_numpy_over_many_updates(monkeypatch):
    rng_batches = [random_batch("CartPole-v0", 16, np.random.default_rng(i)) for i in range(4)]
    learners = {}
    for backend in ("numpy", "numba"):
        monkeypatch.setenv(backend_module.BACKEND_VARIABLE, backend)
        learner = Learner(make_config("cq2l", env_id="CartPole-v0", seed=1))
        for step in range(60):
            learner.update(rng_batches[step % 4])
        learners[backend] = learner
    for name in ("A", "B"):
        for key, value in learners["numba"].networks[name].params.items():
            np.testing.assert_allclose(value, learners["numpy"].networks[name].params[key], rtol=0, atol=1e-10)


def test_backend_is_chosen_in_one_place(monkeypatch):
    monkeypatch.delenv(backend_module.BACKEND_VARIABLE, raising=False)
    assert backend_module.selected_backend() == "numba"
    monkeypatch.setenv(backend_module.BACKEND_VARIABLE, "NumPy")
    assert backend_module.selected_backend() == "numpy"
    assert QuantumQ.for_env("CartPole-v0").circuit.kernels is None
    monkeypatch.setenv(backend_module.BACKEND_VARIABLE, "fortran")
    with pytest.raises(ValueError, match="CQ2L_BACKEND"):
        QuantumQ.for_env("CartPole-v0")
    monkeypatch.setattr(backend_module, "numba_available", lambda: False)
    monkeypatch.setenv(backend_module.BACKEND_VARIABLE, "numba")
    with pytest.raises(ValueError, match="not installed"):
        backend_module.selected_backend()
    monkeypatch.delenv(backend_module.BACKEND_VARIABLE)
    assert backend_module.selected_backend() == "numpy"


def test_package_works_without_numba(tmp_path):
    # numba made unimportable: the default is the numpy path, and training, checkpoints
    # and serving all run on it.
    script = """
import sys
sys.modules["numba"] = None
import numpy as np
from cq2l_ros.bench import random_batch
from cq2l_ros.checkpoint import GreedyPolicy
from cq2l_ros.learners import Learner, default_learning_rates, make_config
from cq2l_ros.quantum.backend import selected_backend
assert selected_backend() == "numpy", selected_backend()
learner = Learner(make_config("cq2l", env_id="CartPole-v0", seed=0))
for i in range(3):
    learner.update(random_batch("CartPole-v0", 16, np.random.default_rng(i)))
policy = GreedyPolicy(learner.checkpoint(include_training_state=False))
print(policy.act(np.zeros(4)), "numba" in sys.modules and sys.modules["numba"] is not None)
"""
    env = {k: v for k, v in __import__("os").environ.items() if k != backend_module.BACKEND_VARIABLE}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[1] == "False"


def test_policy_serves_a_compiled_answer_equal_to_the_learner(monkeypatch):
    monkeypatch.setenv(backend_module.BACKEND_VARIABLE, "numba")
    learner = Learner(make_config("cq2l", env_id="Acrobot-v1", encoding="arctan", seed=2))
    policy = GreedyPolicy(learner.checkpoint(include_training_state=False))
    obs = np.random.default_rng(0).normal(size=6)
    np.testing.assert_allclose(policy.q_values(obs), learner.q_values(obs), atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.25])
def test_compiled_loss_equals_the_numpy_helpers(alpha):
    from cq2l_ros.learners import cq2l_loss_and_grad, double_q_target
    from cq2l_ros.quantum.backend import kernels

    rng = np.random.default_rng(int(alpha * 4))
    q_s, q_x, q_y = (rng.normal(scale=2, size=(9, 3)) for _ in range(3))
    q_x[0] = [1.0, 1.0, 0.5]  # a tie: the first maximum, as np.argmax
    q_x[1, 2] = np.nan  # a NaN counts as the maximum, as np.argmax
    actions, rewards = rng.integers(0, 3, size=9), rng.normal(size=9)
    terminated = rng.random(9) < 0.3
    targets = double_q_target(q_x, q_y, rewards, terminated, 0.99)
    assert np.all(np.isfinite(targets))  # row 1's target is Q_Y at the NaN's action
    want = cq2l_loss_and_grad(q_s, actions, targets, alpha, 0.7)
    got = kernels().double_q_loss(q_s, q_x, q_y, actions, rewards, terminated, 0.99, alpha, 0.7)
    np.testing.assert_allclose(got[:2], want[:2], rtol=1e-14)
    np.testing.assert_allclose(got[2], np.mean(q_s), rtol=1e-14)
    np.testing.assert_allclose(got[3], want[2], rtol=0, atol=1e-15)
