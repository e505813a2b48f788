"""Double DQN pieces (train/dqn.py): Eq. 4 by hand, the ε schedule, the trainer's
observations against the numpy encoder, target sync and exact resume."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from gdm_edge.config import build, load_toml
from gdm_edge.env import EnvConfig, GDMEnv, episode_rng
from gdm_edge.errors import ConfigError
from train.checkpoint import load_training_state, save_training_state
from train.dqn import Trainer, beta_at, double_dqn_target, dqn_loss, epsilon, gas_reward_weights, train_episode_seed
from train.evaluate import evaluate
from train.qnet import QNet
from train.qpolicy import TorchQPolicy
from train.train_config import NORM_STREAM, VALID_STREAM, QNetConfig, TrainConfig

CONFIGS = Path(__file__).resolve().parents[1] / "train" / "configs"
TINY_ENV = EnvConfig(grid_size=10, budget=12)
TINY_NET = QNetConfig(conv1_channels=4, conv2_channels=8, hidden=(16,), padding=0)


def tiny(**kw) -> TrainConfig:
    base = dict(episodes=4, env=TINY_ENV, qnet=TINY_NET, batch_size=8, learning_starts=8)
    base.update(kw)
    return TrainConfig(**base)


def test_double_dqn_target_by_hand():
    q_online_next = torch.tensor([[1.0, 3.0, 2.0, 0.0], [5.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 2.0]])
    q_target_next = torch.tensor([[10.0, 20.0, 30.0, 40.0], [7.0, 8.0, 9.0, 6.0], [1.0, 2.0, 3.0, -1.0]])
    reward = torch.tensor([1.0, -4.0, 0.5])
    bootstrap = torch.tensor([1.0, 0.0, 1.0])
    y = double_dqn_target(q_online_next, q_target_next, reward, bootstrap, gamma=0.9)
    # online argmax: 1, 0, 3 -> target scores 20, (7, not bootstrapped), -1
    assert y.tolist() == pytest.approx([1 + 0.9 * 20, -4.0, 0.5 + 0.9 * -1.0])
    # plain DQN (max of the target net) would give 37 and 3.2: DDQN differs
    assert y[0].item() != pytest.approx(1 + 0.9 * 40)


class Table(nn.Module):
    """Q(s) = W · s for one-hot states: row s of the table, set by hand."""

    def __init__(self, table):
        super().__init__()
        self.lin = nn.Linear(len(table), 4, bias=False)
        with torch.no_grad():
            self.lin.weight.copy_(torch.tensor(table).T)

    def forward(self, x):
        return self.lin(x)


def test_dqn_loss_is_the_is_weighted_mse_against_eq4():
    online = Table([[1.0, 2.0, 0.0, 0.0], [0.0, 0.0, 3.0, 1.0], [4.0, 0.0, 0.0, 5.0]])
    target = Table([[0.0, 0.0, 0.0, 0.0], [10.0, 20.0, 30.0, 40.0], [1.0, 2.0, 3.0, 4.0]])
    eye = torch.eye(3)
    batch = {
        "obs": eye[[0, 2]],
        "action": torch.tensor([1, 3]),
        "reward": torch.tensor([1.0, 2.0]),
        "next_obs": eye[[1, 2]],
        "bootstrap": torch.tensor([1.0, 0.0]),
    }
    w = torch.tensor([1.0, 0.5])
    loss, td = dqn_loss(online, target, batch, w, gamma=0.5)
    # sample 0: Q(s0,1)=2; s'=1: online argmax = 2 -> target 30 -> Y = 1 + 0.5*30 = 16, δ = 14
    # sample 1: Q(s2,3)=5; terminal -> Y = 2, δ = -3
    assert td.tolist() == pytest.approx([14.0, -3.0])
    assert loss.item() == pytest.approx((1.0 * 14**2 + 0.5 * 9) / 2)
    loss.backward()  # gradient reaches the online network only
    assert online.lin.weight.grad is not None and target.lin.weight.grad is None


def test_epsilon_schedule_table2():
    assert epsilon(0, 0.9, 0.01, 800) == pytest.approx(0.9)
    assert epsilon(800, 0.9, 0.01, 800) == pytest.approx(0.01 + 0.89 / math.e)
    assert epsilon(5000, 0.9, 0.01, 800) == pytest.approx(0.01 + 0.89 * math.exp(-6.25))
    t = epsilon(torch.tensor([0.0, 800.0]), 0.9, 0.01, 800)
    assert t.tolist() == pytest.approx([0.9, 0.01 + 0.89 / math.e])
    assert beta_at(0.0, 0.4, 1.0) == 0.4 and beta_at(0.5, 0.4, 1.0) == pytest.approx(0.7) and beta_at(2, 0.4, 1) == 1.0


def test_trainer_epsilon_per_episode_and_per_step():
    tr = Trainer(tiny(num_envs=3))
    assert tr.episode_epsilon(800, 3).tolist() == pytest.approx(
        [epsilon(k, 0.9, 0.01, 800) for k in (800, 801, 802)], rel=1e-6)
    tr2 = Trainer(tiny(eps_decay_unit="step", eps_decay=10.0))
    tr2.env_steps = 10
    assert tr2.episode_epsilon(0, 1).tolist() == pytest.approx([0.01 + 0.89 / math.e], rel=1e-6)


@pytest.mark.parametrize("bootstrap_last", [True, False])
def test_trainer_stores_what_the_numpy_env_and_encoder_produce(bootstrap_last):
    cfg = tiny(num_envs=3, seed=5, bootstrap_last_step=bootstrap_last)
    tr = Trainer(cfg)
    rows = tr.run_batch(3)
    B, T = 3, cfg.env.budget
    rep = tr.replay
    assert rep.size == B * T
    for b in range(B):
        env = GDMEnv(cfg.env, cfg.gases)
        obs = env.reset(seed=train_episode_seed(cfg.seed, b))
        for t in range(T):
            slot = t * B + b
            np.testing.assert_array_equal(rep.obs[slot].numpy(), obs)
            obs, r, done, info = env.step(int(rep.action[slot]))
            np.testing.assert_array_equal(rep.next_obs[slot].numpy(), obs)
            assert rep.reward[slot].item() == pytest.approx(r, abs=1e-5)
            assert rep.bootstrap[slot].item() == (1.0 if (not done or bootstrap_last) else 0.0)
        assert rows[b]["unique_cells"] == info["unique_cells"]
        assert rows[b]["mse"] == pytest.approx(info["mse"], rel=1e-9)
        assert rows[b]["reward"] == pytest.approx(info["reward"], rel=1e-9)


def test_gas_reward_weights_equalise_greedys_mean_reward_across_types():
    """w_g · R_g is one constant, the mean of the R_g, where R_g is greedy's mean episodic reward on type g
    over the norm stream's fields; the stable type (a narrower plume: shorter fitted length scales, so more
    posterior variance left per cell) earns more and is weighted less."""
    from train.baselines import GreedyPolicy

    gases = ("very_unstable", "very_stable")
    w = gas_reward_weights(TINY_ENV, gases, seed=3, episodes=12)
    R = {g: float(np.mean(evaluate(GreedyPolicy(), TINY_ENV, g, 12, seed=(NORM_STREAM, 3), batch_size=5,
                                   progress=False).per_episode["reward"])) for g in gases}
    assert R["very_stable"] > R["very_unstable"] > 0
    for g in gases:
        assert w[g] * R[g] == pytest.approx(np.mean(list(R.values())), rel=1e-12)
    assert w["very_unstable"] > 1.0 > w["very_stable"]
    assert gas_reward_weights(TINY_ENV, ("neutral",), seed=3) == {"neutral": 1.0}
    # its own fields: not the validation stream's
    other = evaluate(GreedyPolicy(), TINY_ENV, "very_stable", 12, seed=(VALID_STREAM, 3), batch_size=12,
                     progress=False)
    assert float(np.mean(other.per_episode["reward"])) != pytest.approx(R["very_stable"], rel=1e-9)


def test_gas_reward_norm_scales_each_stored_reward_by_its_episodes_type_and_nothing_else():
    """With no update yet the two runs act alike; every replay reward is the Eq. 3 reward of the numpy env
    times the weight of its episode's gas, and the logged episode metrics are Eq. 3's."""
    gases = "very_unstable,very_stable"
    plain = Trainer(tiny(gas=gases, num_envs=4, seed=7, learning_starts=1000))
    normed = Trainer(tiny(gas=gases, num_envs=4, seed=7, learning_starts=1000, gas_reward_norm="greedy"))
    assert plain.reward_weights == {"very_unstable": 1.0, "very_stable": 1.0}
    assert normed.reward_weights == gas_reward_weights(TINY_ENV, ("very_unstable", "very_stable"), seed=7)
    rows_p, rows_n = plain.run_batch(4), normed.run_batch(4)
    drop = lambda rows: [{k: v for k, v in r.items() if k != "loss"} for r in rows]  # noqa: E731 (nan: no update)
    assert drop(rows_p) == drop(rows_n)  # same actions, same Eq. 3 metrics
    assert {r["gas"] for r in rows_n} == {"very_unstable", "very_stable"}  # both weights in play
    B, T = 4, TINY_ENV.budget
    torch.testing.assert_close(normed.replay.action[: B * T], plain.replay.action[: B * T])
    for b in range(B):
        env = GDMEnv(TINY_ENV, ("very_unstable", "very_stable"))
        env.reset(seed=train_episode_seed(7, b))
        w = normed.reward_weights[rows_n[b]["gas"]]
        for t in range(T):
            slot = t * B + b
            _, r, _, _ = env.step(int(normed.replay.action[slot]))
            assert normed.replay.reward[slot].item() == pytest.approx(w * r, abs=1e-5)
            assert plain.replay.reward[slot].item() == pytest.approx(r, abs=1e-5)


def test_training_fields_are_not_the_evaluation_fields():
    cfg = TINY_ENV
    a, b = GDMEnv(cfg), GDMEnv(cfg)
    a.reset(seed=train_episode_seed(0, 0))
    b.reset(seed=(0, 0))  # gdm-eval's episode 0 with seed 0
    assert not np.allclose(a.truth, b.truth)
    assert episode_rng(train_episode_seed(0, 1)).random() != episode_rng(train_episode_seed(0, 0)).random()


def test_validation_fields_are_neither_training_nor_test_fields():
    a, b, c = GDMEnv(TINY_ENV), GDMEnv(TINY_ENV), GDMEnv(TINY_ENV)
    a.reset(seed=(VALID_STREAM, 0, 0))  # validation episode 0 of training seed 0
    b.reset(seed=(0, 0))                # gdm-eval --seed 0, episode 0
    c.reset(seed=train_episode_seed(0, 0))
    assert not np.allclose(a.truth, b.truth) and not np.allclose(a.truth, c.truth)


@pytest.mark.parametrize("select_by,gas", [("mse", "neutral"), ("reward", "neutral"), ("mse_geomean", "all")])
def test_validation_keeps_the_best_snapshot_and_its_score_is_reproducible(select_by, gas):
    cfg = tiny(episodes=6, num_envs=1, validate_every=2, validate_episodes=8, select_by=select_by, lr=0.01, gas=gas)
    tr = Trainer(cfg)
    tr.train()
    rows = tr.validation_rows
    assert [r["episode"] for r in rows] == [2, 4, 6]
    scores = [r[select_by] for r in rows]
    best = int(np.argmax(scores) if select_by == "reward" else np.argmin(scores))
    assert tr.best["episode"] == rows[best]["episode"] and rows[-1]["best_episode"] == rows[best]["episode"]
    # an independent re-evaluation of the kept weights reproduces the recorded validation score
    net = QNet(TINY_ENV.grid_size, TINY_NET)
    net.load_state_dict(tr.selected_weights())
    again = evaluate(TorchQPolicy(net, TINY_ENV), TINY_ENV, cfg.gases, 8, seed=(VALID_STREAM, cfg.seed),
                     progress=False)
    res = again.summary()
    if select_by == "mse_geomean":  # by hand: each type's mean, then their geometric mean
        types = sorted(set(again.gas))
        assert len(types) > 1  # 8 mixed episodes: the geometric mean is not the plain mean here
        means = [np.mean([m for m, g in zip(again.per_episode["mse"], again.gas) if g == t]) for t in types]
        assert rows[best][select_by] == pytest.approx(math.prod(means) ** (1 / len(means)), rel=1e-9)
        assert rows[best][select_by] != pytest.approx(rows[best]["mse"], rel=1e-6)
    else:
        assert res[select_by]["mean"] == pytest.approx(rows[best][select_by], rel=1e-9)
    # ... and the training network itself was not disturbed by validating (still in train mode, same weights)
    assert tr.online.training
    if rows[best]["episode"] != 6:
        assert any(not torch.equal(v, tr.online.state_dict()[k]) for k, v in tr.selected_weights().items())


def test_without_validation_the_model_is_the_last_network_and_validating_changes_no_training():
    plain = Trainer(tiny(episodes=4, num_envs=2))
    plain.train()
    assert plain.best is None and plain.validation_rows == []
    for k, v in plain.selected_weights().items():
        assert torch.equal(v, plain.online.state_dict()[k])
    checked = Trainer(tiny(episodes=4, num_envs=2, validate_every=1, validate_episodes=4))
    checked.train()
    assert len(checked.validation_rows) == 2
    for k, v in plain.online.state_dict().items():  # same last network: validation draws on no training stream
        assert torch.equal(v, checked.online.state_dict()[k]), k


def test_updates_follow_the_configured_ratio_and_target_syncs_every_tau_episodes():
    cfg = tiny(episodes=3, num_envs=1, updates_per_step=0.5, target_update_episodes=2)
    tr = Trainer(cfg)
    tr.run_batch(1)
    # 12 transitions; updates start once 8 are stored: credit 0.5 for each of transitions 8..12 -> 2
    assert tr.updates == 2
    assert tr.target_syncs == 0
    assert any(not torch.equal(p, q) for p, q in zip(tr.online.state_dict().values(), tr.target.state_dict().values()))
    tr.run_batch(1)
    assert tr.target_syncs == 1
    assert all(torch.equal(p, q) for p, q in zip(tr.online.state_dict().values(), tr.target.state_dict().values()))


def test_resume_from_a_checkpoint_file_continues_exactly(tmp_path):
    cfg = tiny(episodes=4, num_envs=2, target_update_episodes=2)
    straight = Trainer(cfg)
    straight.train()
    first = Trainer(cfg)
    assert first.train(stop_after=2) is False
    path = tmp_path / "checkpoint.pt"
    save_training_state(path, {"any": "config"}, first.state_dict())
    saved_cfg, state = load_training_state(path)
    resumed = Trainer(cfg)
    resumed.load_state_dict(state)
    assert resumed.episodes_done == 2 and resumed.replay.size == first.replay.size
    assert resumed.train() is True
    assert resumed.updates == straight.updates and resumed.env_steps == straight.env_steps
    for k, v in straight.online.state_dict().items():
        assert torch.equal(v, resumed.online.state_dict()[k]), k
    assert torch.equal(straight.replay.tree.leaves, resumed.replay.tree.leaves)


def test_a_checkpoint_from_another_kind_of_device_resumes_with_new_seeded_streams(caplog):
    """A CUDA generator's state (16 bytes) cannot be set on a CPU generator (5056): such a resume
    (or the reverse) seeds the exploration and replay streams anew, from the seed and the episode."""
    cfg = tiny(episodes=4, num_envs=2, target_update_episodes=2)
    first = Trainer(cfg)
    first.train(stop_after=2)
    state = first.state_dict()
    assert state["rng"]["device"] == "cpu"
    same = Trainer(cfg)
    same.load_state_dict(state)
    assert torch.equal(same.explore_gen.get_state(), first.explore_gen.get_state())
    foreign = dict(state, rng={**state["rng"], "device": "cuda", "explore": torch.zeros(16, dtype=torch.uint8),
                               "replay": torch.zeros(16, dtype=torch.uint8)})
    runs = []
    for _ in range(2):
        tr = Trainer(cfg)
        with caplog.at_level("WARNING", logger="train.dqn"):
            tr.load_state_dict(foreign)  # the same state twice: loading it must not let a training change it
        assert "cuda generators'" in caplog.text and "episode 2" in caplog.text
        assert not torch.equal(tr.explore_gen.get_state(), first.explore_gen.get_state())
        assert tr.train() is True
        runs.append(tr)
    for k, v in runs[0].online.state_dict().items():  # the new streams are seeded: the same twice
        assert torch.equal(v, runs[1].online.state_dict()[k]), k
    old = dict(state, rng={k: v for k, v in state["rng"].items() if k != "device"})  # before 2026-12-18: cpu
    Trainer(cfg).load_state_dict(old)


def test_a_state_dict_is_a_copy_both_ways():
    """A state taken, or a state loaded, is not changed by training on: the optimizer's own
    state_dict() and load_state_dict() keep the live tensors (Adam's moments)."""
    cfg = tiny(episodes=4, num_envs=2, target_update_episodes=2)
    tr = Trainer(cfg)
    tr.train(stop_after=2)
    state = tr.state_dict()
    before = copy.deepcopy(state)
    tr.train(stop_after=1)
    again = Trainer(cfg)
    again.load_state_dict(state)
    again.train()

    def same(a, b):
        if isinstance(a, torch.Tensor):
            return torch.equal(a, b)
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        return a == b

    assert same(state["optimizer"], before["optimizer"])
    assert same(state["online"], before["online"])
    # and it did train: Adam's first moments moved
    moved = tr.state_dict()["optimizer"]["state"][0]["exp_avg"]
    assert not torch.equal(moved, before["optimizer"]["state"][0]["exp_avg"])


def _request_mid_batch(tr: Trainer, batch: int, flag: str, after_steps: int = 3) -> None:
    """Set ``tr.<flag>`` in the middle of the next batch (as Ctrl-C does, from outside the loop)."""
    env = tr.env(batch)
    step, n = env.step, [0]

    def counting(actions):
        n[0] += 1
        if n[0] == after_steps:
            setattr(tr, flag, True)
        return step(actions)

    env.step = counting


def test_a_stop_requested_mid_batch_finishes_the_batch_and_resumes_exactly(tmp_path):
    cfg = tiny(episodes=6, num_envs=2, target_update_episodes=2)
    straight = Trainer(cfg)
    straight.train()
    first = Trainer(cfg)
    first.train(stop_after=2)
    _request_mid_batch(first, 2, "stop_requested")
    assert first.train() is False
    assert first.episodes_done == 4 and first.env_steps == 4 * cfg.env.budget  # the batch in flight was finished
    path = tmp_path / "checkpoint.pt"
    save_training_state(path, {"any": "config"}, first.state_dict())
    resumed = Trainer(cfg)
    resumed.load_state_dict(load_training_state(path)[1])
    assert resumed.train() is True
    assert resumed.updates == straight.updates and resumed.env_steps == straight.env_steps
    for k, v in straight.online.state_dict().items():
        assert torch.equal(v, resumed.online.state_dict()[k]), k


def test_an_abort_mid_batch_stops_at_once_and_keeps_what_it_learnt():
    cfg = tiny(episodes=6, num_envs=2)
    tr = Trainer(cfg)
    tr.train(stop_after=2)
    updates = tr.updates
    _request_mid_batch(tr, 2, "abort_requested", after_steps=5)
    assert tr.run_batch(2) is None
    assert tr.episodes_done == 2 and tr.env_steps == 2 * cfg.env.budget + 2 * 5  # 5 steps of 2 episodes
    assert tr.updates > updates  # its updates are kept (a resume plays the episodes again)


def test_paper_toml_is_table2_and_the_defaults():
    cfg = build(TrainConfig, load_toml(CONFIGS / "paper.toml"))
    assert cfg == TrainConfig()
    assert (cfg.episodes, cfg.env.budget, cfg.buffer_capacity, cfg.batch_size) == (5000, 77, 20000, 32)
    assert (cfg.gamma, cfg.lr, cfg.target_update_episodes) == (0.9, 0.00025, 100)
    assert (cfg.eps_start, cfg.eps_end, cfg.eps_decay, cfg.env.gp.beta) == (0.9, 0.01, 800.0, 1.0)
    assert cfg.updates_per_step == 1.0 and cfg.num_envs == 1
    fast = build(TrainConfig, load_toml(CONFIGS / "fast.toml"))
    assert fast.num_envs > 1 and fast.updates_per_step < 1.0


@pytest.mark.parametrize("field,value", [("episodes", -1), ("episodes", 0), ("gamma", 1.0), ("eps_decay_unit", "hour"),
                                         ("gas", "plasma"), ("buffer_capacity", 4), ("device", "tpu"),
                                         ("validate_every", -1), ("validate_episodes", 0), ("select_by", "loss"),
                                         ("keep_snapshots", "yes"), ("time_limit_s", -1.0),
                                         ("gas_reward_norm", "type")])
def test_bad_config_values_are_config_errors(field, value):
    with pytest.raises(ConfigError) as e:
        tiny(**{field: value})
    assert e.value.name == field or field == "gas"


def _trainer_on_a_fake_clock(monkeypatch, config, batch_s, check_s):
    """A Trainer whose clock advances only by ``batch_s`` per batch and by the next of ``check_s`` (then its
    last value) per validation check."""
    import types

    import train.dqn as dqn_module

    clock = [0.0]
    monkeypatch.setattr(dqn_module, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    tr = Trainer(config)
    real_batch, real_validate = tr.run_batch, tr.validate
    lengths = list(check_s)

    def run_batch(batch):
        rows = real_batch(batch)
        clock[0] += batch_s
        return rows

    def validate():
        row = real_validate()
        clock[0] += lengths.pop(0) if len(lengths) > 1 else lengths[0]
        return row

    tr.run_batch, tr.validate = run_batch, validate
    return tr


def test_time_limit_is_a_budget_the_run_ends_within(monkeypatch):
    """time_limit_s stops before the batch that, with the closing validation, would pass the budget. A fake
    clock makes each batch take 10 s and each check 5 s: with 60 s the run validates at episode 4 (45 s), plays
    episode 5 (55 s: one more batch and a check would end at 70 s), validates it and ends at 60 s. Stopping only
    once the limit had passed (the rule before) would play episode 6 and end at 70 s."""
    tr = _trainer_on_a_fake_clock(monkeypatch, tiny(episodes=20, validate_every=4, validate_episodes=2,
                                                    time_limit_s=60.0), 10.0, [5.0])
    assert tr.train() is False and tr.time_limited
    assert tr.episodes_done == 5 and [r["episode"] for r in tr.validation_rows] == [4, 5]
    assert tr.wall_s == 60.0 and [r["wall_s"] for r in tr.validation_rows] == [45.0, 60.0]


def test_time_limit_margin_is_the_slowest_check_so_far(monkeypatch):
    """A check's length varies (it plays the policy's paths), so the budget reserves the slowest one so far.
    Fake clock: 10 s per batch; the checks at episodes 2 and 4 take 8 s and 2 s, any later one 8 s; 65 s budget.
    After episode 4 (50 s) one more batch and an 8 s check would end at 68 s, so the run ends there, at 50 s.
    Reserving only the last check (2 s) would play episode 5 (60 s) and its 8 s closing check would end at 68 s."""
    tr = _trainer_on_a_fake_clock(monkeypatch, tiny(episodes=20, validate_every=2, validate_episodes=2,
                                                    time_limit_s=65.0), 10.0, [8.0, 2.0, 8.0])
    assert tr.train() is False and tr.time_limited
    assert tr.episodes_done == 4 and [r["episode"] for r in tr.validation_rows] == [2, 4]
    assert tr.wall_s == 50.0 <= tr.cfg.time_limit_s
    # the margin survives a resume: with 75 s, episode 5 ends at 60 s, one more batch and an 8 s check would end
    # at 78 s, so it validates episode 5 and stops at 68 s. A resume that forgot the 8 s check would play
    # episode 6 (70 s) and its due check would end at 78 s.
    state = tr.state_dict()
    assert state["counters"]["slowest_check_s"] == 8.0
    again = _trainer_on_a_fake_clock(monkeypatch, tiny(episodes=20, validate_every=2, validate_episodes=2,
                                                       time_limit_s=75.0), 10.0, [8.0])
    again.load_state_dict(state)
    assert again.slowest_check_s == 8.0
    assert again.train() is False and again.time_limited
    assert again.episodes_done == 5 and [r["episode"] for r in again.validation_rows] == [2, 4, 5]
    assert again.wall_s == 68.0 <= again.cfg.time_limit_s


def test_a_diverged_training_stops_before_its_batch_counts():
    """lr 1e6: the loss is NaN within the first updates.  The batch raises instead of counting, so no
    metrics row, checkpoint or model.pt carries NaN weights (whose greedy policy picks action 0 forever)."""
    from train.dqn import TrainingDiverged

    t = Trainer(tiny(episodes=8, lr=1e6, grad_clip_norm=0.0))
    with pytest.raises(TrainingDiverged, match="loss became nan"):
        t.train()
    assert t.episodes_done == 0
    ok = Trainer(tiny(episodes=2))
    ok.train()
    with torch.no_grad():  # weights gone bad in the last update of a batch, with a finite loss
        next(ok.online.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(TrainingDiverged, match="no longer all finite"):
        ok.run_batch(1)
    assert ok.episodes_done == 2


def test_gdm_train_reports_a_divergence_and_writes_no_nan_model(tmp_path, capsys):
    from gdm_edge.cli import run
    from train.train_cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text("episodes = 8\nlr = 1e6\ngrad_clip_norm = 0.0\nbatch_size = 8\nlearning_starts = 8\n"
                   "[env]\ngrid_size = 10\nbudget = 12\n[qnet]\nconv1_channels = 4\nconv2_channels = 8\n"
                   "hidden = [16]\npadding = 0\n")
    rc = run(main, ["--config", str(cfg), "--out", str(tmp_path / "run"), "--no-progress", "--validate-every", "0"],
             "gdm-train")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and "Traceback" not in "\n".join(err)
    assert "loss became nan" in err[-1] and "no checkpoint was written" in err[-1] and "lower lr" in err[-1], err
    assert not (tmp_path / "run" / "model.pt").exists() and not (tmp_path / "run" / "checkpoint.pt").exists()


def test_a_second_ctrl_c_during_a_validation_check_stops_it_and_a_resume_checks_again(monkeypatch):
    """The first Ctrl-C lets the batch and its check finish; a second one (``abort_requested``) stopped
    only a batch in flight, so a long check ran to its end and only a third signal ended the run (with no
    checkpoint). Now the check stops at its next move, records nothing, and the resumed run checks again
    with the same result a run never interrupted has."""
    import train.dqn as dqn

    cfg = tiny(episodes=4, num_envs=2, validate_every=2, validate_episodes=6)
    plain = Trainer(cfg)
    assert plain.train() is True
    tr = Trainer(cfg)
    real, calls = dqn.evaluate, []

    def interrupted_twice(*a, **kw):  # Ctrl-C, Ctrl-C as the check begins
        calls.append(kw["abort"])
        tr.stop_requested = tr.abort_requested = True
        return real(*a, **kw)

    monkeypatch.setattr(dqn, "evaluate", interrupted_twice)
    assert tr.train() is False
    assert len(calls) == 1 and tr.episodes_done == 2 and tr.validation_rows == [] and tr.best is None
    monkeypatch.setattr(dqn, "evaluate", real)
    tr.stop_requested = tr.abort_requested = False
    assert tr.train() is True
    assert [r["episode"] for r in tr.validation_rows] == [2, 4]
    for mine, theirs in zip(tr.validation_rows, plain.validation_rows):
        assert mine["mse"] == theirs["mse"] and mine["reward"] == theirs["reward"]
    for k, v in plain.selected_weights().items():
        assert torch.equal(v, tr.selected_weights()[k]), k


def test_a_run_whose_closing_check_a_second_ctrl_c_stopped_is_not_finished(monkeypatch):
    """The last batch done, its closing check stopped (Ctrl-C, Ctrl-C): train() said the run had finished,
    though the check that chooses model.pt was never made (gdm-train then exited 0, not 130). Now it says
    not, and the resume runs the check and finishes."""
    import train.dqn as dqn

    cfg = tiny(episodes=2, num_envs=2, validate_every=2, validate_episodes=6)
    tr = Trainer(cfg)
    real = dqn.evaluate

    def interrupted_twice(*a, **kw):
        tr.stop_requested = tr.abort_requested = True
        return real(*a, **kw)

    monkeypatch.setattr(dqn, "evaluate", interrupted_twice)
    assert tr.train() is False
    assert tr.episodes_done == 2 and tr.validation_rows == []
    monkeypatch.setattr(dqn, "evaluate", real)
    tr.stop_requested = tr.abort_requested = False
    assert tr.train() is True
    assert [r["episode"] for r in tr.validation_rows] == [2]


def test_evaluate_stops_when_abort_says_so():
    from train.evaluate import EvaluationAborted
    from train.baselines import RandomPolicy

    moves = []

    def abort():
        moves.append(1)
        return len(moves) > 5

    with pytest.raises(EvaluationAborted, match="stopped after 0 of 3 episodes"):
        evaluate(RandomPolicy(seed=0), TINY_ENV, "neutral", 3, abort=abort, progress=False)
    assert len(moves) == 6
