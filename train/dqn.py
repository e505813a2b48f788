"""GDM-Net's trainer: Double DQN with prioritized replay and the GP reward
(paper Sec. IV, Algorithm 1, Eq. 4; defaults = Table II).

Per environment step (Algorithm 1, lines 5–12), for B episodes at once:

* act ε-greedily on the online network ``Q_φ`` (uniform over the four
  actions with probability ε, as the paper: a blocked move stays and earns
  −4β²);
* step the batched environment (GP update and Eq. 3 reward inside it);
* store ``(s, a, R, s', bootstrap)`` in the prioritized replay;
* take ``updates_per_step`` gradient steps per stored transition (1 = the
  paper's ratio), each on ``batch_size`` prioritized samples with the
  Double-DQN target of Eq. 4::

      Y = R + γ · bootstrap · Q_φ⁻(s', argmax_a' Q_φ(s', a'))

  and the IS-weighted squared error ``mean_i w_i (Y_i − Q_φ(s_i, a_i))²``
  (Eq. 5, MSE); |Y − Q| becomes the new priority.

Per episode: ε follows ``ε_end + (ε_start − ε_end)·exp(−count/decay)`` where
``count`` is the number of episodes before this one (``eps_decay_unit =
"episode"``, the default: with Table II's decay 800 over 5000 episodes ε
reaches 0.34 at episode 800 and 0.05 by 2500) or of environment steps
(``"step"``, as PyTorch's DQN tutorial counts; with decay 800 ε is at its floor
after about 50 episodes).  The target network is copied from the online one
every ``target_update_episodes`` episodes (hard update, line 13).

The last transition of an episode leaves the robot with no budget, but the
observation carries no clock; by default it is *bootstrapped* like any other
(time-limit truncation, docs/training.md says why); ``bootstrap_last_step =
false`` makes it terminal instead.
"""

from __future__ import annotations

import logging
import math
import random
import time
from typing import Callable

import numpy as np
import torch
from torch import nn

from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError, GdmError
from gdm_edge.plume import GAS_NAMES
from train.batched_env import BatchedGDMEnv
from train.evaluate import EvaluationAborted, evaluate
from train.memory import require_memory
from train.provenance import NOT_RECORDED, host_info, trajectory_differences
from train.qpolicy import TorchQPolicy
from train.qnet import QNet
from train.replay import PrioritizedReplay
from train.train_config import NORM_EPISODES, NORM_STREAM, SELECT_LOWER_IS_BETTER, TRAIN_STREAM, VALID_STREAM, TrainConfig

log = logging.getLogger(__name__)


# -- schedules (pure functions, unit-tested) --------------------------------
def epsilon(count: float | torch.Tensor, start: float, end: float, decay: float):
    """``ε = end + (start − end) · exp(−count / decay)`` (Table II: exponential decay)."""
    if isinstance(count, torch.Tensor):
        return end + (start - end) * torch.exp(-count / decay)
    return end + (start - end) * math.exp(-count / decay)


def beta_at(progress: float, start: float, end: float) -> float:
    """IS exponent, linear from ``start`` to ``end`` as ``progress`` goes 0 → 1."""
    return start + (end - start) * min(max(progress, 0.0), 1.0)


def gas_reward_weights(env_config: EnvConfig, gases: tuple[str, ...], seed: int,
                       episodes: int = NORM_EPISODES) -> dict[str, float]:
    """``gas_reward_norm = "greedy"``'s weight per gas type, ``w_g = mean_h R_h / R_g`` (R_g: greedy's
    mean episodic reward on type g over fields ``(NORM_STREAM, seed, k)``, k < episodes); 1.0 for one type."""
    if len(gases) == 1:
        return {gases[0]: 1.0}
    from train.baselines import GreedyPolicy

    scale = {}
    for g in gases:
        res = evaluate(GreedyPolicy(), env_config, g, episodes, seed=(NORM_STREAM, seed),
                       batch_size=min(episodes, 250), progress=False)
        scale[g] = float(np.mean(res.per_episode["reward"]))
    if min(scale.values()) <= 0:
        raise ConfigError("gas_reward_norm", "greedy", "'none' for this environment (greedy's mean reward on "
                          f"{min(scale, key=scale.get)} is {min(scale.values()):.3g}, not > 0)")
    mean = float(np.mean(list(scale.values())))
    return {g: mean / r for g, r in scale.items()}


def train_episode_seed(seed: int, episode: int) -> tuple[int, int, int]:
    return (TRAIN_STREAM, int(seed), int(episode))


def seed_everything(seed: int) -> None:
    """The one place where training seeds python and torch. numpy randomness comes only from
    seeded Generators (the environment's and the episodes'), never from numpy's global state."""
    random.seed(seed)
    torch.manual_seed(seed)


# -- Eq. 4 and Eq. 5 --------------------------------------------------------
def double_dqn_target(q_online_next: torch.Tensor, q_target_next: torch.Tensor, reward: torch.Tensor,
                      bootstrap: torch.Tensor, gamma: float) -> torch.Tensor:
    """Eq. 4: ``Y = R + γ · bootstrap · Q_target(s', argmax_a Q_online(s', a))``."""
    a_star = q_online_next.argmax(dim=1, keepdim=True)
    return reward + gamma * bootstrap * q_target_next.gather(1, a_star).squeeze(1)


def dqn_loss(online: nn.Module, target: nn.Module, batch: dict, weights: torch.Tensor, gamma: float):
    """IS-weighted MSE between ``Q_φ(s, a)`` and the Double-DQN target; returns ``(loss, td_error)``."""
    with torch.no_grad():
        y = double_dqn_target(online(batch["next_obs"]), target(batch["next_obs"]), batch["reward"],
                              batch["bootstrap"], gamma)
    q = online(batch["obs"]).gather(1, batch["action"].view(-1, 1)).squeeze(1)
    td = y - q
    return (weights * td * td).mean(), td.detach()


class TrainingDiverged(GdmError):
    """The loss or the online network's weights stopped being finite: nothing more can be learnt."""


def resolve_device(name: str) -> torch.device:
    if not (name == "cpu" or name.startswith("cuda")):
        raise ConfigError("device", name, "'cpu' or 'cuda'")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("device", name, "'cpu' (no CUDA device is available to this torch)")
    return torch.device(name)


class Trainer:
    """Algorithm 1 over B batched episodes.  ``train()`` runs to ``config.episodes``;
    ``state_dict``/``load_state_dict`` capture everything a resume needs."""

    def __init__(self, config: TrainConfig):
        self.cfg = config
        seed_everything(config.seed)
        torch.set_num_threads(config.threads)
        self.device = resolve_device(config.device)
        if self.device.type == "cuda":
            # the same seed, the same network on a GPU too: cuDNN's fastest convolution algorithms
            # (and the autotuner's choice among them) are not bitwise reproducible (process-wide setting)
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
        self.gases = config.gases
        l = config.env.grid_size
        self.online = QNet(l, config.qnet).to(self.device)
        self.target = QNet(l, config.qnet).to(self.device)
        self.target.load_state_dict(self.online.state_dict())
        self.target.requires_grad_(False)
        # one fused kernel for all parameters (CPU and CUDA): fewer small ops per update
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=config.lr, fused=True)
        fixed, per = BatchedGDMEnv.state_bytes(config.env)
        require_memory("buffer_capacity", config.buffer_capacity, {
            "replay buffer": PrioritizedReplay.bytes_for(config.buffer_capacity, (3, l, l)),
            f"{config.num_envs} episodes' GP state": fixed + per * config.num_envs,
            "a validation episode's": per if config.validate_every else 0}, self.device,
            "lower buffer_capacity or num_envs, or use a smaller grid")
        self.replay = PrioritizedReplay(config.buffer_capacity, (3, l, l), config.per_alpha, config.per_eps,
                                        self.device)
        # gas_reward_norm: the factor on each stored reward, per gas index, in the environment's dtype
        self.reward_weights = {g: 1.0 for g in self.gases}
        self._reward_w = None
        if config.gas_reward_norm == "greedy":
            self.reward_weights = gas_reward_weights(config.env, self.gases, config.seed)
            self._reward_w = torch.tensor([self.reward_weights.get(g, 1.0) for g in GAS_NAMES], dtype=torch.float64,
                                          device=self.device)
        self.explore_gen = torch.Generator(device=self.device).manual_seed(config.seed * 2 + 1)
        self.replay_gen = torch.Generator(device=self.device).manual_seed(config.seed * 2 + 2)
        self._env: BatchedGDMEnv | None = None
        self.episodes_done = 0
        self.env_steps = 0
        self.updates = 0
        self.update_credit = 0.0
        self.target_syncs = 0
        self.wall_s = 0.0
        self.stop_requested = False  # stop after the batch in flight
        self.time_limited = False  # the last train() stopped at time_limit_s
        self.slowest_check_s = 0.0  # the longest validation check so far, resumes included (time_limit_s's margin)
        self.abort_requested = False  # stop in the middle of it
        # model selection on held-out validation fields (validate_every > 0)
        self.validation_rows: list[dict] = []
        self.best: dict | None = None  # {"episode", "score", "weights"}
        # the hosts this run trained on (train/provenance.py); a resume elsewhere appends one
        self.here = host_info(config.threads, self.device)
        self.hosts: list[dict] = [self.here]
        self.host_change: list[str] = []  # what the last resume changed of TRAJECTORY_FIELDS

    # -- acting -------------------------------------------------------------
    def env(self, batch: int) -> BatchedGDMEnv:
        if self._env is None or self._env.B != batch:
            self._env = BatchedGDMEnv(self.cfg.env, self.gases, batch, self.device, torch.float64,
                                      seed=self.cfg.seed)
        return self._env

    def act(self, obs: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """ε-greedy on ``Q_φ``; both random draws are always made (reproducible streams)."""
        B = obs.shape[0]
        with torch.no_grad():
            greedy = self.online(obs).argmax(1)
        explore = torch.rand(B, generator=self.explore_gen, device=self.device) < eps
        rand = torch.randint(0, 4, (B,), generator=self.explore_gen, device=self.device)
        return torch.where(explore, rand, greedy)

    def episode_epsilon(self, first_episode: int, batch: int) -> torch.Tensor:
        c = self.cfg
        if c.eps_decay_unit == "episode":
            k = torch.arange(first_episode, first_episode + batch, device=self.device, dtype=torch.float32)
        else:
            k = torch.full((batch,), float(self.env_steps), device=self.device)
        return epsilon(k, c.eps_start, c.eps_end, c.eps_decay)

    # -- learning -----------------------------------------------------------
    def update(self) -> torch.Tensor:
        c = self.cfg
        beta = beta_at(self.episodes_done / c.episodes, c.per_beta_start, c.per_beta_end)
        idx, batch, w = self.replay.sample(c.batch_size, beta, self.replay_gen)
        loss, td = dqn_loss(self.online, self.target, batch, w, c.gamma)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if c.grad_clip_norm > 0:
            nn.utils.clip_grad_norm_(self.online.parameters(), c.grad_clip_norm)
        self.optimizer.step()
        self.replay.update_priorities(idx, td)
        self.updates += 1
        return loss.detach()

    def _updates_due(self, new_transitions: int) -> int:
        c = self.cfg
        if len(self.replay) < max(c.batch_size, c.learning_starts):
            return 0
        self.update_credit += new_transitions * c.updates_per_step
        n = int(self.update_credit + 1e-9)
        self.update_credit -= n
        return n

    # -- one batch of episodes ---------------------------------------------------
    def run_batch(self, batch: int) -> list[dict] | None:
        """Play ``batch`` episodes together (Algorithm 1, lines 2–12).  Returns their
        metrics rows.  ``stop_requested`` (a first Ctrl-C) lets the batch finish — train()
        then stops after it, and a resume from there is the uninterrupted run's continuation,
        bit for bit; ``abort_requested`` returns None mid-episode (the partial episodes are
        not counted, their transitions and updates are kept: a resume plays them again)."""
        c = self.cfg
        env = self.env(batch)
        first = self.episodes_done
        obs = env.reset([train_episode_seed(c.seed, k) for k in range(first, first + batch)])
        eps = self.episode_epsilon(first, batch)
        loss_sum = torch.zeros((), device=self.device)
        n_upd = 0
        done = False
        keep = torch.ones(batch, device=self.device)
        last = torch.full((batch,), 1.0 if c.bootstrap_last_step else 0.0, device=self.device)
        while not done:
            if c.eps_decay_unit == "step":
                eps = self.episode_epsilon(first, batch)
            action = self.act(obs, eps)
            next_obs, reward, done = env.step(action)
            if self._reward_w is not None:
                reward = reward * self._reward_w[env.gas_index]
            self.replay.add(obs, action, reward, next_obs, last if done else keep)
            self.env_steps += batch
            for _ in range(self._updates_due(batch)):
                loss_sum += self.update()
                n_upd += 1
            obs = next_obs
            if self.abort_requested and not done:
                return None
        m = {k: v.detach().cpu().numpy() for k, v in env.metrics().items()}
        gidx = env.gas_index.cpu().numpy()
        eps_np = eps.detach().cpu().numpy()
        loss = float(loss_sum) / n_upd if n_upd else float("nan")
        if (n_upd and not math.isfinite(loss)) or not all(bool(torch.isfinite(p).all()) for p in self.online.parameters()):
            # from here every update is NaN, and a checkpoint or model.pt would carry NaN weights, whose
            # greedy policy picks the first action forever: stop, before this batch counts
            raise TrainingDiverged(f"the loss became {loss:g} in episodes {first}-{first + batch - 1} (update "
                                   f"{self.updates}) and the network's weights are no longer all finite")
        self.episodes_done += batch
        if self.episodes_done // c.target_update_episodes > self.target_syncs:
            self.target.load_state_dict(self.online.state_dict())
            self.target_syncs = self.episodes_done // c.target_update_episodes
        return [
            {
                "episode": first + b,
                "gas": GAS_NAMES[int(gidx[b])],
                "reward": float(m["reward"][b]),
                "unique_cells": int(m["unique_cells"][b]),
                "mse": float(m["mse"][b]),
                "uncertainty": float(m["uncertainty"][b]),
                "epsilon": float(eps_np[b]),
                "loss": loss,
                "updates": self.updates,
                "env_steps": self.env_steps,
            }
            for b in range(batch)
        ]

    # -- model selection ----------------------------------------------------
    def validate(self) -> dict | None:
        """Score the current greedy (masked) policy on the validation fields; keep it if best.
        Returns the validation row (means of the four metrics); None when ``abort_requested`` stopped
        it (nothing is recorded: a resume runs the check again, on the same fields)."""
        c = self.cfg
        pol = TorchQPolicy(self.online, c.env, name="validation", mask=True, device=self.device)
        try:
            res = evaluate(pol, c.env, self.gases, c.validate_episodes, seed=(VALID_STREAM, c.seed),
                           batch_size=min(c.validate_episodes, 500), device=str(self.device), progress=False,
                           abort=lambda: self.abort_requested)
        except EvaluationAborted:
            return None
        finally:
            self.online.train()
        row = {"episode": self.episodes_done, **{k: v["mean"] for k, v in res.summary().items()},
               "mse_geomean": mse_geomean(res.per_episode["mse"], res.gas)}
        score = row[c.select_by]
        lower = SELECT_LOWER_IS_BETTER[c.select_by]
        if self.best is None or (score < self.best["score"] if lower else score > self.best["score"]):
            self.best = {"episode": self.episodes_done, "score": float(score),
                         "weights": {k: v.detach().cpu().clone() for k, v in self.online.state_dict().items()}}
        row["best_episode"] = self.best["episode"]
        self.validation_rows.append(row)
        return row

    def _validation_due(self, finished: bool) -> bool:
        c = self.cfg
        if c.validate_every <= 0 or self.episodes_done == 0:
            return False
        last = self.validation_rows[-1]["episode"] if self.validation_rows else 0
        if last == self.episodes_done:
            return False
        return finished or self.episodes_done // c.validate_every > last // c.validate_every

    def selected_weights(self) -> dict:
        """The model's weights: the best validated snapshot, else the online network's."""
        if self.best is not None:
            return self.best["weights"]
        return {k: v.detach().cpu() for k, v in self.online.state_dict().items()}

    def stop_at(self, stop_after: int | None = None) -> int:
        """The episode count ``train(stop_after=...)`` stops at: ``config.episodes``, or the first batch
        boundary at or past ``stop_after`` more episodes (whole batches of ``num_envs``: a batch cut short
        plays other episodes together than the uncut run does, which a resume could not continue bit for bit)."""
        c = self.cfg
        if stop_after is None:
            return c.episodes
        return min(c.episodes, self.episodes_done + -(-stop_after // c.num_envs) * c.num_envs)

    def train(self, on_batch: Callable[[list[dict]], None] | None = None, stop_after: int | None = None,
              on_validate: Callable[[dict], None] | None = None) -> bool:
        """Run batches until ``config.episodes`` (or ``stop_after`` more episodes, rounded up to whole
        batches: ``stop_at``).  Returns True when the run finished (its closing validation check too),
        False when it stopped early."""
        c = self.cfg
        goal = self.stop_at(stop_after)
        t0 = time.perf_counter()
        wall0 = self.wall_s

        def check(finished: bool) -> None:
            if self._validation_due(finished):
                tv = time.perf_counter()
                row = self.validate()
                if row is None:  # a second Ctrl-C during the check
                    return
                self.slowest_check_s = max(self.slowest_check_s, time.perf_counter() - tv)
                self.wall_s = wall0 + time.perf_counter() - t0
                row["wall_s"] = self.wall_s
                if on_validate is not None:
                    on_validate(row)

        self.time_limited = False
        check(self.episodes_done >= c.episodes)  # a resume after a check a second Ctrl-C stopped: that check first
        while self.episodes_done < goal and not self.stop_requested and not self.abort_requested:
            tb = time.perf_counter()
            rows = self.run_batch(min(c.num_envs, goal - self.episodes_done))
            batch_s = time.perf_counter() - tb
            if rows is not None:
                check(self.episodes_done >= c.episodes)
            self.wall_s = wall0 + time.perf_counter() - t0
            if rows is None:
                break
            for r in rows:
                r["wall_s"] = self.wall_s
            if on_batch is not None:
                on_batch(rows)
            if self.abort_requested:  # a second Ctrl-C during the check: the batch counts, a resume checks again
                break
            # a budget: stop where one more batch (timed as the last) and the closing check (timed as the
            # slowest so far: a check's length varies with the policy's paths) would pass it
            ahead = batch_s + (self.slowest_check_s if c.validate_every > 0 else 0.0)
            if 0 < c.time_limit_s < self.wall_s + ahead and self.episodes_done < c.episodes:
                self.time_limited = True  # the network since the last check is validated too: model.pt = the best by now
                check(True)
                break
        self.wall_s = wall0 + time.perf_counter() - t0
        # not finished while the closing check is left to do (a second Ctrl-C stopped it: a resume runs it)
        return self.episodes_done >= c.episodes and not self._validation_due(True)

    # -- resume -------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything a resume needs, as data ``torch.load(weights_only=True)`` accepts."""
        env_rng = self._env.rng.bit_generator.state if self._env is not None else None
        return {
            "online": {k: v.detach().cpu().clone() for k, v in self.online.state_dict().items()},
            "target": {k: v.detach().cpu().clone() for k, v in self.target.state_dict().items()},
            "optimizer": _cpu_copy(self.optimizer.state_dict()),  # the optimizer's own dict holds its live tensors
            "replay": self.replay.state_dict(),
            "counters": {
                "episodes_done": self.episodes_done,
                "env_steps": self.env_steps,
                "updates": self.updates,
                "update_credit": self.update_credit,
                "target_syncs": self.target_syncs,
                "wall_s": self.wall_s,
                "time_limited": self.time_limited,  # this stop was time_limit_s's (a finished job, not Ctrl-C)
                "slowest_check_s": self.slowest_check_s,
            },
            "validation": {"rows": [dict(r) for r in self.validation_rows],
                           "best": None if self.best is None else dict(self.best)},
            "hosts": [dict(h) for h in self.hosts],
            "rng": {
                "python": _plain_random_state(random.getstate()),
                "torch": torch.get_rng_state(),
                "explore": self.explore_gen.get_state(),
                "replay": self.replay_gen.get_state(),
                "device": self.device.type,  # whose generators those two states are (cpu and cuda ones differ)
                "env": env_rng,
            },
        }

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(_cpu_copy(state["optimizer"]))  # it keeps the tensors it is given
        for g in self.optimizer.param_groups:  # a resume may change the learning rate
            g["lr"] = self.cfg.lr
        self.replay.load_state_dict(state["replay"])
        cnt = state["counters"]
        self.episodes_done = int(cnt["episodes_done"])
        self.env_steps = int(cnt["env_steps"])
        self.updates = int(cnt["updates"])
        self.update_credit = float(cnt["update_credit"])
        self.target_syncs = int(cnt["target_syncs"])
        self.wall_s = float(cnt["wall_s"])
        self.slowest_check_s = float(cnt.get("slowest_check_s", 0.0))  # not in checkpoints before 2026-12-17
        val = state.get("validation") or {"rows": [], "best": None}
        if self.cfg.validate_every <= 0 and self.episodes_done < self.cfg.episodes:
            # resumed with validation off: the model is the last network again (a finished run, which trains
            # nothing, keeps its checks: its model is still the snapshot they chose)
            val = {"rows": [], "best": None}
        self.validation_rows = [dict(r) for r in val["rows"] if int(r["episode"]) <= self.episodes_done]
        self.best = None if val["best"] is None else dict(val["best"])
        here = self.here
        saved = [dict(h) for h in state.get("hosts", [])]
        if not saved:  # a checkpoint from before 2026-12-17 does not say where it ran
            self.hosts, self.host_change = [{"cpu": NOT_RECORDED}, here], []
        else:
            self.host_change = trajectory_differences(saved[-1], here)
            self.hosts = saved + [here] if self.host_change else saved
        rng = state["rng"]
        random.setstate(_random_state_from(rng["python"]))
        torch.set_rng_state(rng["torch"])
        saved_device = rng.get("device", "cpu")  # checkpoints before 2026-12-18: all trained on the cpu
        if saved_device == self.device.type:
            self.explore_gen.set_state(rng["explore"])
            self.replay_gen.set_state(rng["replay"])
        else:  # a CUDA generator's state does not fit a CPU one (nor the reverse): new streams, still seeded
            self.explore_gen.manual_seed(self._resumed_stream_seed(1))
            self.replay_gen.manual_seed(self._resumed_stream_seed(2))
            log.warning("the checkpoint's exploration and replay streams are %s generators': this resume on %s "
                        "draws them anew (seeded by the seed and episode %d), so it does not continue the %s "
                        "run bit for bit", saved_device, self.device.type, self.episodes_done, saved_device)
        if rng.get("env") is not None:
            self.env(self.cfg.num_envs).rng.bit_generator.state = rng["env"]

    def _resumed_stream_seed(self, stream: int) -> int:
        """The seed of exploration (1) or replay (2) sampling after a resume on another kind of device."""
        return int(np.random.SeedSequence([self.cfg.seed, stream, self.episodes_done]).generate_state(1)[0])


def mse_geomean(mse, gas: tuple[str, ...] | list[str]) -> float:
    """The geometric mean over the gas types of each type's mean of ``mse`` (per episode, of type
    ``gas[k]``): it ranks policies as the geometric mean of their MSE relative to any fixed reference
    per type (greedy's, say) would, so a type of small errors weighs as much as one of large errors."""
    mse, gas = np.asarray(mse, dtype=np.float64), np.asarray(gas)
    return float(np.exp(np.mean([np.log(mse[gas == g].mean()) for g in dict.fromkeys(gas.tolist())])))


def _cpu_copy(obj):
    """``obj`` with every tensor in it (through dicts, lists and tuples) a detached CPU copy."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, dict):
        return {k: _cpu_copy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cpu_copy(v) for v in obj)
    return obj


def _plain_random_state(st: tuple) -> list:
    return [st[0], list(st[1]), st[2]]


def _random_state_from(st: list) -> tuple:
    return (int(st[0]), tuple(int(v) for v in st[1]), st[2])
