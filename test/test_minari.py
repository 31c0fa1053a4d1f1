"""Minari datasets in and out: a dataset made by Minari's own DataCollector round-trips
through a bag, and training on it equals training on the bag."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from cq2l_ros.checkpoint import Checkpoint
from cq2l_ros.cli import main
from cq2l_ros.data.bags import read_bag
from cq2l_ros.data.dataset import Transitions
from cq2l_ros.data.minari_io import MinariError, episode_buffers, is_minari_source, read_minari

minari = pytest.importorskip("minari", reason="minari is an optional extra (requirements.txt)")
pytest.importorskip("h5py", reason="minari's HDF5 storage (minari[hdf5]) is an optional extra (requirements.txt)")
pytest.importorskip("jax", reason="minari's DataCollector needs jax (minari[create]), an optional extra")


@pytest.fixture
def datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def collect(dataset_id: str, env_id: str = "CartPole-v1", episodes: int = 6, max_steps: int | None = None):
    """A dataset of a random policy, recorded by Minari's DataCollector."""
    import gymnasium as gym
    from minari import DataCollector

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = DataCollector(gym.make(env_id, max_episode_steps=max_steps) if max_steps else gym.make(env_id))
    env.action_space.seed(0)
    for episode in range(episodes):
        env.reset(seed=episode)
        done = False
        while not done:
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            done = terminated or truncated
    dataset = env.create_dataset(dataset_id=dataset_id, algorithm_name="random")
    env.close()
    return dataset


def episodes_of(dataset) -> list[tuple]:
    return [(np.asarray(e.observations), np.asarray(e.actions), np.asarray(e.rewards),
             np.asarray(e.terminations), np.asarray(e.truncations)) for e in dataset.iterate_episodes()]


def test_datacollector_dataset_round_trips_through_a_bag(datasets, tmp_path):
    # max_episode_steps 12: most random CartPole episodes are truncated, some terminated
    original = collect("cartpole/random-v0", max_steps=12)
    before = episodes_of(original)
    assert any(t[-1] for *_, t in before) and any(t[-1] for *_, t, _ in before)
    bag = tmp_path / "bag"
    assert main(["import-minari", "minari:cartpole/random-v0", str(bag), "--rows-per-message", "5"]) == 0
    contents = read_bag(bag)
    assert contents.metadata["env_id"] == "CartPole-v1"
    assert contents.metadata["minari_dataset_id"] == "cartpole/random-v0"
    direct = read_minari("minari:cartpole/random-v0").transitions
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated"):
        assert np.array_equal(getattr(contents.transitions, name), getattr(direct, name)), name
    assert len(contents.transitions.episode_bounds()) == len(before)

    assert main(["export-minari", str(bag), "cartpole/back-v0"]) == 0
    back = minari.load_dataset("cartpole/back-v0")
    after = episodes_of(back)
    assert len(after) == len(before)
    for a, b in zip(before, after):
        for x, y in zip(a, b):
            assert x.shape == y.shape and np.array_equal(x, y)
    assert back.spec.env_spec.id == "CartPole-v1"
    # the folder works as well as the id
    assert is_minari_source(datasets / "cartpole" / "back-v0")
    assert len(read_minari(datasets / "cartpole" / "back-v0").transitions) == len(direct)


def test_training_on_the_dataset_equals_training_on_the_bag(datasets, tmp_path, monkeypatch):
    monkeypatch.setenv("CQ2L_BACKEND", "numpy")  # either backend gives equality; numpy needs no compiling
    collect("cartpole/train-v0", env_id="CartPole-v0", episodes=4)
    bag = tmp_path / "bag"
    assert main(["import-minari", "minari:cartpole/train-v0", str(bag)]) == 0
    common = ["--steps", "12", "--eval-every", "1000", "--eval-episodes", "1", "--select", "none", "--quiet", "--json"]
    assert main(["train", "minari:cartpole/train-v0", "--out", str(tmp_path / "a"), *common]) == 0
    assert main(["train", str(bag), "--out", str(tmp_path / "b"), *common]) == 0
    a = Checkpoint.load(tmp_path / "a" / "checkpoint.json")
    b = Checkpoint.load(tmp_path / "b" / "checkpoint.json")
    assert a.metadata["updates"] == b.metadata["updates"] == 12
    for name in a.networks:
        for param, value in a.networks[name].items():
            assert np.array_equal(value, b.networks[name][param]), (name, param)
    fresh = Checkpoint.load(tmp_path / "a" / "checkpoint.json")  # training moved the parameters
    assert fresh.metadata["env_id"] == "CartPole-v0"


def test_what_a_bag_cannot_hold_is_refused(datasets, tmp_path, capsys):
    rows = Transitions(np.arange(8.0).reshape(4, 2), np.array([0, 1, 0, 1]), np.ones(4),
                       np.arange(2.0, 10.0).reshape(4, 2), np.array([False, True, False, False]), np.zeros(4, bool))
    rows.next_obs[2] += 1  # row 2's s' is not row 3's s
    with pytest.raises(MinariError, match="row 2's next observation"):
        episode_buffers(rows)
    assert main(["import-minari", "minari:nothing/here-v0", str(tmp_path / "x")]) == 2
    assert "no local Minari dataset nothing/here-v0" in capsys.readouterr().err
    assert not is_minari_source(tmp_path)


def test_info_reads_a_minari_dataset(datasets, capsys):
    collect("cartpole/info-v0", env_id="CartPole-v0", episodes=3)
    assert main(["info", "minari:cartpole/info-v0", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["env_id"] == "CartPole-v0" and info["episodes"] == 3


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


def test_an_unfinished_last_episode_is_exported_truncated(datasets, tmp_path):
    from test_bags import make_transitions

    from cq2l_ros.data.bags import write_bag

    bag = write_bag(tmp_path / "bag", make_transitions(25), metadata={"env_id": "CartPole-v0"})  # 10, 10, 5 open
    assert main(["export-minari", str(bag), "cartpole/open-v0"]) == 0
    episodes = episodes_of(minari.load_dataset("cartpole/open-v0"))
    assert [len(rewards) for _, _, rewards, _, _ in episodes] == [10, 10, 5]
    *_, terminations, truncations = episodes[-1]
    assert truncations[-1] and not terminations[-1] and not truncations[:-1].any()
    assert [t[-1] for *_, t, _ in episodes[:2]] == [True, True]  # the finished ones keep their flags
    back = read_minari("minari:cartpole/open-v0").transitions
    assert len(back.episode_bounds()) == 3 and back.truncated[-1]


def test_the_bundled_bag_exports_with_its_provenance_and_reference_scores(datasets, capsys):
    from cq2l_ros.evaluation import evaluate_policy
    from cq2l_ros.resources import BUNDLED_BAG

    bag = read_bag(BUNDLED_BAG)
    assert main(["export-minari", str(BUNDLED_BAG), "cartpole/bundled-v0"]) == 0
    dataset = minari.load_dataset("cartpole/bundled-v0")
    last = dataset[len(dataset) - 1]
    start, stop = bag.transitions.episode_bounds()[-1]
    assert not bag.transitions.truncated[-1] and not bag.transitions.terminated[-1]
    # the bag's unfinished last episode ends truncated, as Minari's DataCollector would mark it
    assert len(last.rewards) == stop - start and last.truncations[-1] and not last.terminations[-1]
    assert not np.any(last.truncations[:-1])

    meta = dataset.storage.metadata
    assert meta["provenance"]["behavior"] == bag.metadata["behavior"] == "dqn"
    assert meta["provenance"]["epsilon"] == 0.3 and meta["provenance"]["seed"] == 100
    assert meta["provenance"]["behavior_config"] == bag.metadata["behavior_config"]
    assert meta["algorithm_name"] == "dqn, epsilon-greedy (epsilon 0.3)"
    assert "dqn" in meta["description"] and "seed 100" in meta["description"] and "1989 episodes" in meta["description"]
    assert meta["author"] == {"cq2l_ros maintainers"} and meta["code_permalink"].startswith("cq2l_ros ")
    assert meta["ref_max_score"] == 200.0
    # the minimum reference: the mean of seeded uniform-random episodes, recomputed here another way
    rng = np.random.default_rng(0)
    random = evaluate_policy(lambda obs: int(rng.integers(2)), "CartPole-v0", 100, 0, "test")
    assert meta["ref_min_score"] == pytest.approx(np.mean(random.returns), abs=1e-9)
    assert 15 < meta["ref_min_score"] < 30  # a random CartPole policy lasts about 22 steps
    assert minari.get_normalized_score(dataset, np.array([200.0]))[0] == pytest.approx(1.0)
    assert capsys.readouterr().err == ""  # no warning reminding of a missing field


def test_export_names_the_author_and_code_given(datasets, tmp_path):
    from test_bags import make_transitions

    from cq2l_ros.data.bags import write_bag

    bag = write_bag(tmp_path / "bag", make_transitions(20), metadata={"env_id": "MountainCar-v0"})
    assert main(["export-minari", str(bag), "car/mine-v0", "--author", "A. Person", "--author-email", "a@b.invalid",
                 "--code-permalink", "https://example.invalid/code/v1"]) == 0
    meta = minari.load_dataset("car/mine-v0").storage.metadata
    assert (meta["author"], meta["author_email"]) == ({"A. Person"}, {"a@b.invalid"})
    assert meta["code_permalink"] == "https://example.invalid/code/v1"
    assert meta["algorithm_name"] == "unknown behaviour" and meta["provenance"] == {"env_id": "MountainCar-v0",
                                                                                      "bag": "bag"}
    assert meta["ref_max_score"] == -110.0 and meta["ref_min_score"] == pytest.approx(-200.0)  # random never arrives


@pytest.mark.parametrize("dataset_id", ["../escape-v0", "cartpole/noversion", "bad id", "/abs/olute-v0",
                                        "cartpole//double-v0", "minari:../../up-v1"])
def test_a_bad_export_id_is_refused_before_anything_is_written(datasets, tmp_path, capsys, dataset_id):
    bag = tmp_path / "bag"
    from test_bags import make_transitions

    from cq2l_ros.data.bags import write_bag

    write_bag(bag, make_transitions(30), metadata={"env_id": "CartPole-v0"})
    datasets.mkdir(parents=True, exist_ok=True)
    before = sorted(p for p in tmp_path.rglob("*") if "bag" not in p.parts)
    assert main(["export-minari", str(bag), dataset_id]) == 2
    err = _one_line_error(capsys)
    assert "expected (namespace/)name-vN" in err and "NoneType" not in err
    assert sorted(p for p in tmp_path.rglob("*") if "bag" not in p.parts) == before
    assert minari.list_local_datasets() == {}


def test_a_failed_export_leaves_no_folder_behind(datasets, tmp_path, capsys, monkeypatch):
    from minari.dataset.minari_storage import MinariStorage
    from test_bags import make_transitions

    from cq2l_ros.data.bags import write_bag

    bag = write_bag(tmp_path / "bag", make_transitions(30), metadata={"env_id": "CartPole-v0"})
    assert main(["export-minari", str(bag), "kept/first-v0"]) == 0

    def disk_full(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(MinariStorage, "update_metadata", disk_full)  # after data/ and its files are made
        for dataset_id in ("kept/second-v0", "fresh/space/third-v0", "alone-v0"):
            assert main(["export-minari", str(bag), dataset_id]) == 2
            assert "No space left on device" in _one_line_error(capsys)
    assert sorted(p.name for p in datasets.iterdir()) == ["kept"]
    assert sorted(p.name for p in (datasets / "kept").iterdir()) == ["first-v0", "namespace_metadata.json"]
    assert list(minari.list_local_datasets()) == ["kept/first-v0"]
    # an existing id is refused, and the dataset there is untouched
    assert main(["export-minari", str(bag), "kept/first-v0"]) == 2
    assert "exists already" in _one_line_error(capsys)
    assert minari.load_dataset("kept/first-v0").total_steps == 30


def test_minari_ids_stay_inside_the_datasets_folder(datasets, tmp_path, capsys):
    from test_bags import make_transitions

    from cq2l_ros.data.minari_io import write_minari

    write_minari(make_transitions(30), "evil-v0", 2, "CartPole-v0")
    outside = tmp_path / "outside"
    (datasets / "evil-v0").rename(outside)  # a real dataset, outside the folder
    for source in ("minari:../outside", f"minari:{outside}", "minari:./../outside-v0", f"minari:{datasets}/../outside"):
        assert main(["info", source]) == 2
        assert "not a Minari dataset id; expected (namespace/)name-vN" in _one_line_error(capsys)
    assert main(["info", str(outside)]) == 0  # named by its folder, a dataset anywhere is read
    capsys.readouterr()
    assert main(["train", "minari:cartpole/missing-v0", "--out", str(tmp_path / "run")]) == 2
    err = _one_line_error(capsys)
    assert "no local Minari dataset cartpole/missing-v0" in err and "download" not in err
    assert not (tmp_path / "run").exists()


def test_a_cartpole_v1_dataset_trains_and_validates_as_cartpole_v0(datasets, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    collect("cartpole/long-v0", env_id="CartPole-v1", episodes=3)
    common = ["--steps", "4", "--eval-every", "1000", "--eval-episodes", "2", "--select", "none", "--quiet", "--json"]
    capsys.readouterr()
    assert main(["train", "minari:cartpole/long-v0", "--out", str(tmp_path / "a"), *common]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["env_id"] == "CartPole-v0" and summary["final_mean_return"] is not None
    assert "trained as CartPole-v0" in captured.err and "500-step time limit" in captured.err
    checkpoint = Checkpoint.load(tmp_path / "a" / "checkpoint.json")
    assert checkpoint.metadata["env_id"] == "CartPole-v0"
    assert checkpoint.metadata["dataset_env_id"] == "CartPole-v1"
    # a bag imported from it keeps both
    assert main(["import-minari", "minari:cartpole/long-v0", str(tmp_path / "bag")]) == 0
    meta = read_bag(tmp_path / "bag").metadata
    assert meta["env_id"] == "CartPole-v1" and meta["task"]["name"] == "CartPole-v0"


def test_a_dataset_of_an_unknown_environment_says_what_to_pass(datasets, tmp_path, capsys, monkeypatch):
    import gymnasium as gym
    from gymnasium.envs.registration import EnvSpec
    from test_bags import make_transitions

    from cq2l_ros.data.minari_io import write_minari

    # a gym id the package does not know (CartPole's physics under another name)
    monkeypatch.setitem(gym.registry, "Pole-v7", EnvSpec("Pole-v7", gym.spec("CartPole-v0").entry_point,
                                                         max_episode_steps=100))
    write_minari(make_transitions(30), "pole/other-v0", 2, "Pole-v7")
    common = ["--steps", "2", "--eval-every", "1000", "--eval-episodes", "1", "--select", "none", "--quiet", "--json"]
    capsys.readouterr()
    assert main(["train", "minari:pole/other-v0", "--out", str(tmp_path / "a"), *common]) == 2
    err = _one_line_error(capsys)
    assert "a dataset of Pole-v7" in err and "--env ID" in err and "--obs-dim and --n-actions" in err
    monkeypatch.setenv("CQ2L_BACKEND", "numpy")
    assert main(["train", "minari:pole/other-v0", "--env", "CartPole-v0", "--out", str(tmp_path / "b"), *common]) == 0
    checkpoint = Checkpoint.load(tmp_path / "b" / "checkpoint.json")
    assert checkpoint.metadata["env_id"] == "CartPole-v0" and checkpoint.metadata["dataset_env_id"] == "Pole-v7"


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_ID_PARTS = st.sampled_from(["a", "cartpole", "..", ".", "", "/", "//", "-v0", "-v12", "x y", "~", "\\", "é", "_", "-"])


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.text(max_size=30), st.lists(_ID_PARTS, max_size=8).map("".join)))
def test_any_accepted_id_names_a_folder_inside_the_datasets_folder(tmp_path_factory, text):
    import os

    from minari.dataset.minari_dataset import parse_dataset_id

    from cq2l_ros.data.minari_io import dataset_folder

    root = tmp_path_factory.getbasetemp() / "ids"
    saved = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)  # hypothesis and function-scoped fixtures do not mix
    try:
        dataset_id, folder = dataset_folder(text)
    except MinariError as err:
        assert "expected (namespace/)name-vN" in str(err) and str(err).isprintable() and len(str(err)) < 400
        return
    finally:
        if saved is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved
    parse_dataset_id(dataset_id)  # Minari's own listing can parse it
    resolved = os.path.normpath(folder)
    assert resolved.startswith(str(root) + os.sep) and resolved == str(folder)
    assert ".." not in folder.relative_to(root).parts
