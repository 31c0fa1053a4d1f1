"""The stacked trainer: S members trained in one computation equal S separate ``Learner`` runs."""

from __future__ import annotations

import numpy as np
import pytest
from test_bags import make_transitions

from cq2l_ros.data.dataset import ReplayBuffer
from cq2l_ros.learners import Learner, make_config
from cq2l_ros.qfunctions import QuantumQ
from cq2l_ros.stacked import StackedLearner, sample_batches, stack_key, train_stacked
from cq2l_ros.training import train_offline

UPDATES = 200
BATCH = 8
#: Different seeds, alphas, schedules and learners (double Q and target networks) sharing one circuit.
MEMBERS = [
    ("cq2l", {"seed": 0, "alpha": 0.1}),
    ("cq2l", {"seed": 1, "alpha": 1.0, "lr_final_fraction": 0.5}),
    ("cq2l_d", {"seed": 2, "alpha": 0.25, "target_update_interval": 30}),
    ("vqdqn", {"seed": 3, "gamma": 0.9, "lr_schedule": "constant"}),
]
BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    __import__("importlib").util.find_spec("numba") is None, reason="numba not installed"))]


def configs(members=MEMBERS):
    return [make_config(name, env_id="CartPole-v0", n_layers=2, batch_size=BATCH, schedule_steps=UPDATES, **kw)
            for name, kw in members]


def visible(phi: np.ndarray) -> np.ndarray:
    """The angles but the last RZ per qubit: it commutes with the Z readout, so its gradient is 0
    up to rounding and Adam (through eps) turns that rounding into steps of ~1e-12 per update;
    the compiled stacked pass rounds its half-angle sines an ulp apart from libm (and the
    CQ2L/D member's softmax from numpy's), so there they drift apart by up to ~1e-10 in 200
    updates without touching any Q-value.
    """
    return np.concatenate([phi[:-1].ravel(), phi[-1, :, :2].ravel()])


def parameters(learner: Learner) -> dict[str, np.ndarray]:
    return {f"{net}.{k}": v.copy() for net, q in learner.networks.items() for k, v in q.params.items()}


@pytest.mark.parametrize("backend", BACKENDS)
def test_stacked_members_draw_the_same_batches_and_end_where_single_runs_end(monkeypatch, backend):
    monkeypatch.setenv("CQ2L_BACKEND", backend)
    data = make_transitions(300)
    buffer = ReplayBuffer.of(data)
    alone, drawn = [], []
    for config in configs():
        learner, batches = Learner(config), []
        for _ in range(UPDATES):
            batches.append(buffer.sample(learner.rng, BATCH))
            learner.update(batches[-1])
        alone.append(learner)
        drawn.append(batches)
    stack = StackedLearner([Learner(c) for c in configs()])
    rows = buffer.transitions().to_rows(np.float64)
    for step in range(UPDATES):
        whole = sample_batches(stack.members, rows, data.obs_dim, BATCH)
        for member in range(len(MEMBERS)):
            batch, want = whole.take(slice(member * BATCH, (member + 1) * BATCH)), drawn[member][step]
            assert np.array_equal(batch.to_rows(np.float64), want.to_rows(np.float64))
        stack.update(whole if step % 2 else [drawn[m][step] for m in range(len(MEMBERS))])
    for single, member in zip(alone, stack.members):
        assert member.updates == single.updates == UPDATES
        want, got = parameters(single), parameters(member)
        assert want.keys() == got.keys()
        for key in want:
            np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-9 if key.endswith("phi") else 1e-12,
                                       err_msg=key)
            if key.endswith("phi"):  # every angle that reaches the readout to rounding
                np.testing.assert_allclose(visible(got[key]), visible(want[key]), rtol=0, atol=1e-13, err_msg=key)
        probe = make_transitions(20, seed=5).obs
        np.testing.assert_allclose(member.q_values(probe), single.q_values(probe), rtol=0, atol=1e-13)
        for name, opt in single.optimizers.items():
            mine = member.optimizers[name]
            assert mine.t == opt.t
            for k in opt.m:
                np.testing.assert_allclose(mine.m[k], opt.m[k], rtol=0, atol=1e-10)
                np.testing.assert_allclose(mine.v[k], opt.v[k], rtol=0, atol=1e-12)
        assert member.rng.bit_generator.state == single.rng.bit_generator.state
    # The members really differ (no member got another's parameters).
    firsts = [parameters(m)["online.phi" if "online.phi" in parameters(m) else "A.phi"] for m in stack.members]
    assert all(not np.allclose(firsts[0], f) for f in firsts[1:])


def test_a_member_checkpoint_resumes_as_a_single_run(monkeypatch):
    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    data = make_transitions(100)
    stack = StackedLearner([Learner(c) for c in configs(MEMBERS[:2])])
    rows = ReplayBuffer.of(data).transitions().to_rows(np.float64)
    for _ in range(3):
        stack.update(sample_batches(stack.members, rows, data.obs_dim, BATCH))
    resumed = Learner.from_checkpoint(stack.members[1].checkpoint())
    assert resumed.updates == 3 and resumed.optimizers["A"].t == 2 and resumed.optimizers["B"].t == 1
    for key, value in parameters(stack.members[1]).items():
        assert np.array_equal(parameters(resumed)[key], value)


def test_train_stacked_records_each_member_as_train_offline_does(monkeypatch, tmp_path):
    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    data = make_transitions(100)
    cfgs = [make_config("cq2l", env_id="CartPole-v0", n_layers=1, batch_size=4, schedule_steps=6, seed=s)
            for s in (0, 1)]
    results = train_stacked([Learner(c) for c in cfgs], data, 6, eval_every=3, eval_episodes=1,
                            checkpoint_paths=[tmp_path / f"m{i}.json" for i in range(2)], checkpoint_every=3,
                            candidate_every=3, keep_candidates=2)
    for i, (config, result) in enumerate(zip(cfgs, results)):
        single = train_offline(Learner(config), data, 6, 3, 1, tmp_path / f"s{i}.json", 3, None, None, 3, 2)
        assert [p.step for p in result.curve] == [p.step for p in single.curve] == [3, 6]
        assert [p.mean_return for p in result.curve] == [p.mean_return for p in single.curve]
        assert [c.metadata["updates"] for c in result.candidates] == [3, 6]
        assert (tmp_path / f"m{i}.json").read_text() == (tmp_path / f"s{i}.json").read_text()


def test_members_of_other_shapes_are_refused():
    assert stack_key(make_config("cql_mlp")) is None
    assert stack_key(make_config("cq2l", n_layers=2)) != stack_key(make_config("cq2l", n_layers=3))
    with pytest.raises(ValueError, match="share one quantum circuit shape"):
        StackedLearner([Learner(make_config("cq2l", n_layers=2)), Learner(make_config("cq2l", n_layers=3))])
    assert isinstance(Learner(make_config("cq2l")).networks["A"], QuantumQ)


def test_warmup_compiles_what_a_run_and_a_sweep_use(monkeypatch):
    from cq2l_ros.app.warmup import warmup
    from cq2l_ros.quantum import backend

    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    assert warmup() == {}
    if not backend.numba_available():
        pytest.skip("numba not installed")
    monkeypatch.setenv("CQ2L_BACKEND", "numba")
    steps = warmup()
    assert {"update (double Q)", "update (target network)", "act", "serve", "stacked update"} <= set(steps)
    k = backend.kernels()
    for kernel in (k.q_update_forward, k.q_backward, k.double_q_loss, k.forward, k.backward, k.serve, k.stacked_update):
        assert kernel.signatures  # compiled (or loaded from the cache) for the types a run passes


@pytest.mark.parametrize("backend", BACKENDS)
def test_stacked_validation_returns_what_each_member_returns_alone(monkeypatch, backend):
    from cq2l_ros.evaluation import evaluate_policy
    from cq2l_ros.stacked import members_actor, stacked_validation

    monkeypatch.setenv("CQ2L_BACKEND", backend)
    data = make_transitions(200)
    members = [("cq2l", {"seed": 0}), ("vqdqn", {"seed": 3}), ("cq2l", {"seed": 4, "encoding": "arctan"})]
    for group in (members[:2], members[2:]):
        stack = StackedLearner([Learner(c) for c in configs(group)])
        rows = ReplayBuffer.of(data).transitions().to_rows(np.float64)
        for _ in range(30):  # policies that differ from their initial ones and from each other
            stack.update(sample_batches(stack.members, rows, data.obs_dim, BATCH))
        obs = make_transitions(50, seed=9).obs
        owners = np.repeat(np.arange(stack.size), len(obs))
        actions = members_actor(stack.members)(owners, np.tile(obs, (stack.size, 1)))
        assert actions.tolist() == [m.act(o) for m in stack.members for o in obs]
        together = stacked_validation(stack.members, 3)
        for member, result in zip(stack.members, together):
            alone = evaluate_policy(member.act, "CartPole-v0", 3, member.config.seed)
            assert result.returns == alone.returns


def test_batches_drawn_ahead_are_the_batches_drawn_one_by_one_and_checkpoints_keep_the_generator(
        monkeypatch, tmp_path):
    from cq2l_ros import stacked, training
    from cq2l_ros.stacked import sample_indices

    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    data = make_transitions(100)
    rows = ReplayBuffer.of(data).transitions().to_rows(np.float64)
    one, ahead = [Learner(c) for c in configs(MEMBERS[:2])], [Learner(c) for c in configs(MEMBERS[:2])]
    block = sample_indices(ahead, len(rows), BATCH, 5)
    for step in range(5):
        want = sample_batches(one, rows, data.obs_dim, BATCH).to_rows(np.float64)
        assert np.array_equal(rows[block[step]], want)
    assert [m.rng.bit_generator.state for m in one] == [m.rng.bit_generator.state for m in ahead]

    saved = []  # (updates, Generator state) at every checkpoint written
    monkeypatch.setattr(training.RunRecord, "save",
                        lambda self: saved.append((self.learner.updates, self.learner.rng.bit_generator.state)))
    monkeypatch.setattr(stacked, "SAMPLE_BLOCK", 2)
    cfgs = [make_config("cq2l", env_id="CartPole-v0", n_layers=1, batch_size=4, schedule_steps=7, seed=s)
            for s in (0, 1)]
    train_stacked([Learner(c) for c in cfgs], data, 7, eval_every=0, eval_episodes=1, checkpoint_every=3)
    together, saved[:] = list(saved), []
    for config in cfgs:
        train_offline(Learner(config), data, 7, 0, 1, None, 3)
    alone = sorted(saved, key=lambda s: (s[0], str(s[1])))
    assert [u for u, _ in together] == [3, 3, 6, 6, 7, 7]
    assert sorted(together, key=lambda s: (s[0], str(s[1]))) == alone
