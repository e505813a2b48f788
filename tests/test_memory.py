"""train/memory.py: a run's big tensors are sized before they are allocated, and a run that cannot fit
is refused (training) or batched smaller (evaluation, whose results do not depend on the batch)."""

import os

import numpy as np
import pytest
import torch

from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.gp import GPConfig
from train import evaluate as evaluate_mod
from train import memory
from train.baselines import GreedyPolicy
from train.batched_env import BatchedGDMEnv
from train.evaluate import batch_that_fits, evaluate
from train.replay import PrioritizedReplay, SumTree


def tensor_bytes(obj) -> int:
    """Bytes of the distinct tensors an object holds (attributes, lists and dicts of them)."""
    seen, total = set(), 0

    def add(t):
        nonlocal total
        if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in seen:
            seen.add(t.untyped_storage().data_ptr())
            total += t.untyped_storage().nbytes()
        elif isinstance(t, (list, tuple)):
            for x in t:
                add(x)
        elif isinstance(t, dict):
            for x in t.values():
                add(x)

    for v in vars(obj).values():
        if isinstance(v, SumTree):
            add(list(vars(v).values()))
        else:
            add(v)
    return total


@pytest.mark.parametrize("capacity", [1, 31, 32, 33, 1000, 33000])
@pytest.mark.parametrize("shape", [(3, 4, 4), (3, 16, 16)])
def test_replay_bytes_for_is_what_the_buffer_allocates(capacity, shape):
    r = PrioritizedReplay(capacity, shape)
    assert PrioritizedReplay.bytes_for(capacity, shape) == tensor_bytes(r)
    assert SumTree.bytes_for(capacity) == sum(t.nbytes for t in [*r.tree.levels, r.tree._cols])


@pytest.mark.parametrize("cfg", [EnvConfig(), EnvConfig(grid_size=24, budget=120, obstacle=True),
                                 EnvConfig(gp=GPConfig(mode="fixed", length_scale=2.0))])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_env_state_bytes_covers_what_a_batch_holds_and_not_much_more(cfg, dtype):
    B = 8
    env = BatchedGDMEnv(cfg, "neutral", B, dtype=dtype)
    obs = env.reset([(0, k) for k in range(B)])
    env.episode_uniforms(0)
    for _ in range(3):
        obs, _, _ = env.step(GreedyPolicy().act(env, obs))
    held = tensor_bytes(env) + sum(np.asarray(p.field(env.grid)).nbytes for p in env.plumes)
    fixed, per = BatchedGDMEnv.state_bytes(cfg, dtype)
    assert held <= fixed + B * per <= 1.5 * held


def test_available_bytes_on_cpu_is_positive_and_at_most_the_machine_s_memory(monkeypatch):
    free = memory.available_bytes("cpu")
    assert free is not None and 0 < free <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    monkeypatch.setattr(memory, "available_bytes", lambda device: 1000)  # the live figure moves between two reads
    assert memory.usable_bytes("cpu") == int(1000 * memory.USABLE)


def test_require_memory_names_the_parts_and_the_room(monkeypatch):
    monkeypatch.setattr(memory, "usable_bytes", lambda device: 3 * memory.GiB)
    memory.require_memory("x", 1, {"a": 2 * memory.GiB, "b": memory.GiB}, "cpu", "do less")  # fits exactly
    with pytest.raises(ConfigError) as e:
        memory.require_memory("x", 1, {"a": 2 * memory.GiB, "b": 2 * memory.GiB, "tiny": 10}, "cpu", "do less")
    msg = str(e.value)
    assert "4.0 GiB (a 2.0 GiB, b 2.0 GiB)" in msg and "3.0 GiB can be used on cpu" in msg and "do less" in msg
    assert "tiny" not in msg and "\n" not in msg
    monkeypatch.setattr(memory, "usable_bytes", lambda device: None)  # cannot tell: no refusal
    memory.require_memory("x", 1, {"a": 10**18}, "cpu", "do less")


def test_evaluation_batches_to_the_memory_and_gives_the_same_results(monkeypatch, caplog):
    cfg = EnvConfig()
    fixed, per = BatchedGDMEnv.state_bytes(cfg, torch.float64)
    full = evaluate(GreedyPolicy(), cfg, "neutral", 10, seed=3, batch_size=10, progress=False)
    sizes = []
    orig = BatchedGDMEnv.__init__

    def spy(self, *a, **k):
        orig(self, *a, **k)
        sizes.append(self.B)

    monkeypatch.setattr(BatchedGDMEnv, "__init__", spy)
    monkeypatch.setattr(evaluate_mod, "usable_bytes", lambda device: fixed + 4 * per + per // 2)
    with caplog.at_level("INFO", logger="train.evaluate"):
        assert batch_that_fits(cfg, 10, torch.float64, "cpu") == 4
    assert "evaluating 4 episodes a batch: 10 would need" in caplog.text
    small = evaluate(GreedyPolicy(), cfg, "neutral", 10, seed=3, batch_size=10, progress=False)
    assert max(sizes) == 4
    for k in full.per_episode:
        np.testing.assert_array_equal(full.per_episode[k], small.per_episode[k])
    monkeypatch.setattr(evaluate_mod, "usable_bytes", lambda device: fixed + per - 1)
    with pytest.raises(ConfigError, match="one episode's GP state"):
        evaluate(GreedyPolicy(), cfg, "neutral", 10, seed=3, batch_size=10, progress=False)


def test_training_that_cannot_fit_is_refused_before_the_replay_is_allocated(monkeypatch):
    from train import dqn
    from train.train_config import TrainConfig

    allocated = []
    monkeypatch.setattr(dqn, "PrioritizedReplay", type("R", (PrioritizedReplay,), {
        "__init__": lambda self, *a, **k: allocated.append(a) or PrioritizedReplay.__init__(self, *a, **k)}))
    cfg = TrainConfig(buffer_capacity=5000, num_envs=4)
    need = PrioritizedReplay.bytes_for(5000, (3, 16, 16))
    monkeypatch.setattr(memory, "usable_bytes", lambda device: need // 2)
    with pytest.raises(ConfigError, match="buffer_capacity 5000: expected a run that fits in memory"):
        dqn.Trainer(cfg)
    assert allocated == []
    monkeypatch.setattr(memory, "usable_bytes", lambda device: 100 * need)
    dqn.Trainer(cfg)
    assert len(allocated) == 1


def _memory_share(spec):
    return {"share": memory._share, "usable": memory.usable_bytes("cpu")}


def test_the_local_engine_s_workers_each_plan_with_their_share_of_the_memory(monkeypatch):
    from train import experiment

    with monkeypatch.context() as m:
        m.setattr(memory, "available_bytes", lambda device: 3000)
        memory.share_between(3)
        try:
            assert memory.usable_bytes("cpu") == int(3000 * memory.USABLE / 3)
        finally:
            memory.share_between(1)
        assert memory.usable_bytes("cpu") == int(3000 * memory.USABLE)
    monkeypatch.setattr(experiment, "run_task", _memory_share)
    seen = []
    experiment.run_local([{"n": 0}, {"n": 1}, {"n": 2}], 2, lambda spec, res: seen.append(res["share"]))
    assert seen == [2, 2, 2] and memory._share == 1  # the driver's own share is untouched
