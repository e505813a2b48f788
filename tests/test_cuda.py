"""`--device cuda`: the batched environment, the replay's sum tree, the Double-DQN update and a whole
training on a GPU, each held to the CPU's result, and a GPU-trained model used where the vehicle's tools
run (CPU: gdm-eval, gdm-export).

Skipped where torch sees no CUDA device, which is every CI machine: `scripts/device_check.sh` runs them
on a GPU machine (docs/training.md, "On a GPU")."""

import json

import numpy as np
import pytest
import torch

from gdm_edge.env import EnvConfig
from gdm_edge.gp import GPConfig
from train.batched_env import BatchedGDMEnv
from train.dqn import Trainer, dqn_loss
from train.qnet import QNet
from train.train_config import QNetConfig, TrainConfig
from train.replay import SumTree

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="needs a CUDA device (scripts/device_check.sh runs these on a GPU machine)")

CUDA = torch.device("cuda")
TINY_ENV = EnvConfig(grid_size=10, budget=12)
TINY_NET = QNetConfig(conv1_channels=4, conv2_channels=8, hidden=(16,), padding=2)


def tiny(**kw) -> TrainConfig:
    base = dict(episodes=6, env=TINY_ENV, qnet=TINY_NET, batch_size=8, learning_starts=8, num_envs=2,
                target_update_episodes=2)
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("cfg", [EnvConfig(gp=GPConfig(mode="fixed")), EnvConfig(obstacle=True, gp=GPConfig(mode="fit"))],
                         ids=["fixed", "fit+obstacle"])
def test_the_batched_env_on_cuda_equals_the_cpu_one(cfg):
    B = 8
    seeds = [(3, k) for k in range(B)]
    envs = [BatchedGDMEnv(cfg, "all", B, device=d, dtype=torch.float64) for d in ("cpu", CUDA)]
    obs = [e.reset(seeds) for e in envs]
    np.testing.assert_array_equal(obs[0].numpy(), obs[1].cpu().numpy())
    rng = np.random.default_rng(2)
    for _ in range(cfg.budget):
        a = torch.as_tensor(rng.integers(0, 4, size=B))
        (o0, r0, d0), (o1, r1, d1) = envs[0].step(a), envs[1].step(a.to(CUDA))
        np.testing.assert_array_equal(o0.numpy()[:, :2], o1.cpu().numpy()[:, :2])  # position and visited: exact
        np.testing.assert_allclose(o0.numpy(), o1.cpu().numpy(), atol=1e-6)
        np.testing.assert_allclose(r0.numpy(), r1.cpu().numpy(), atol=1e-8)
        assert d0 == d1
    m0, m1 = envs[0].metrics(), envs[1].metrics()
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        np.testing.assert_allclose(m0[k].numpy(), m1[k].cpu().numpy(), rtol=1e-7, atol=1e-8, err_msg=k)


def test_the_sum_tree_on_cuda_finds_the_cpu_leaves():
    g = torch.Generator().manual_seed(0)
    values = torch.rand(1000, generator=g, dtype=torch.float64) * (torch.rand(1000, generator=g) < 0.7)
    trees = [SumTree(1000, device=d) for d in ("cpu", CUDA)]
    for t in trees:
        t.set(torch.arange(1000, device=t.device), values.to(t.device))
    u = torch.rand(4096, generator=g, dtype=torch.float64) * float(trees[0].total)
    assert torch.equal(trees[0].find(u), trees[1].find(u.to(CUDA)).cpu())
    assert float(trees[1].total) == pytest.approx(float(values.sum()), rel=1e-12)


def test_one_double_dqn_loss_and_gradient_on_cuda_equal_the_cpu_ones():
    torch.manual_seed(0)
    online, target = QNet(16), QNet(16)
    g = torch.Generator().manual_seed(1)
    batch = {"obs": torch.rand(32, 3, 16, 16, generator=g), "next_obs": torch.rand(32, 3, 16, 16, generator=g),
             "action": torch.randint(0, 4, (32,), generator=g), "reward": torch.rand(32, generator=g),
             "bootstrap": torch.ones(32)}
    w = torch.rand(32, generator=g)
    out = []
    for d in ("cpu", CUDA):
        on, tg = QNet(16).to(d), QNet(16).to(d)
        on.load_state_dict(online.state_dict())
        tg.load_state_dict(target.state_dict())
        loss, td = dqn_loss(on, tg, {k: v.to(d) for k, v in batch.items()}, w.to(d), gamma=0.9)
        loss.backward()
        out.append((loss.item(), td.cpu(), [p.grad.cpu() for p in on.parameters()]))
    assert out[0][0] == pytest.approx(out[1][0], rel=1e-4)
    torch.testing.assert_close(out[0][1], out[1][1], rtol=1e-4, atol=1e-5)
    for a, b in zip(out[0][2], out[1][2]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


def test_a_cuda_training_is_deterministic_and_resumes_exactly():
    cfg = tiny(device="cuda")
    a, b = Trainer(cfg), Trainer(cfg)
    a.train()
    b.train()
    for k, v in a.online.state_dict().items():
        assert torch.equal(v, b.online.state_dict()[k]), k
    first = Trainer(cfg)
    assert first.train(stop_after=2) is False
    resumed = Trainer(cfg)
    resumed.load_state_dict(first.state_dict())
    assert resumed.train() is True
    assert resumed.updates == a.updates > 0
    for k, v in a.online.state_dict().items():
        assert torch.equal(v, resumed.online.state_dict()[k]), k
    assert torch.equal(a.replay.tree.leaves, resumed.replay.tree.leaves)


def test_a_cuda_checkpoint_resumes_on_the_cpu():
    gpu = Trainer(tiny(device="cuda"))
    gpu.train(stop_after=2)
    cpu = Trainer(tiny(device="cpu"))
    cpu.load_state_dict(gpu.state_dict())
    assert cpu.train() is True and cpu.episodes_done == 6
    assert all(p.device.type == "cpu" for p in cpu.online.parameters())


def test_gdm_train_on_cuda_writes_a_model_that_gdm_eval_and_gdm_export_use_on_the_cpu(tmp_path, capsys):
    from export.cli import main as export_main
    from train.evaluate import evaluate
    from train.qpolicy import TorchQPolicy
    from train.train_cli import main as train_main

    out = tmp_path / "run"
    assert train_main(["--config", "fast", "--episodes", "64", "--validate-every", "0", "--device", "cuda",
                       "--out", str(out), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["episodes"] == 64
    ckpt = torch.load(out / "model.pt", weights_only=True)  # no map_location: every tensor is a CPU tensor
    assert all(v.device.type == "cpu" for v in ckpt["state_dict"].values())
    evals = [evaluate(TorchQPolicy.load(out / "model.pt", device=d), EnvConfig(), "neutral", 20, seed=0,
                      device=d, progress=False).summary() for d in ("cpu", "cuda")]
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        assert evals[0][k]["mean"] == pytest.approx(evals[1][k]["mean"], rel=1e-6), k
    assert export_main([str(out / "model.pt"), "-o", str(tmp_path / "m.onnx"), "--json"]) == 0
    assert (tmp_path / "m.onnx").stat().st_size > 0
