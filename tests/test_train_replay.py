"""Sum-tree and proportional prioritized replay (train/replay.py) against hand computations."""

import math

import pytest
import torch

from train.replay import PrioritizedReplay, SumTree


def test_sum_tree_levels_hold_sums_and_find_inverts_the_prefix_sum():
    t = SumTree(5, fanout=2)
    assert [lvl.numel() for lvl in t.levels] == [8, 4, 2, 1]
    t.set(torch.arange(5), torch.tensor([1.0, 2.0, 3.0, 4.0, 0.0]))
    assert t.total.item() == 10.0
    assert t.levels[1].tolist() == [3.0, 7.0, 0.0, 0.0]
    # cumulative sums 1, 3, 6, 10: u in [0,1) -> 0, [1,3) -> 1, [3,6) -> 2, [6,10) -> 3
    u = torch.tensor([0.0, 0.999, 1.0, 2.5, 3.0, 5.99, 6.0, 9.99])
    assert t.find(u).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    # u at (or by round-off past) the total never lands on the empty leaf 4
    assert t.find(torch.tensor([10.0, 10.5])).tolist() == [3, 3]


def test_sum_tree_update_refreshes_ancestors_like_a_rebuild():
    t = SumTree(20000)  # fan-out 32: 32768 leaves, 3 levels above
    assert [lvl.numel() for lvl in t.levels] == [32768, 1024, 32, 1]
    g = torch.Generator().manual_seed(0)
    vals = torch.rand(20000, generator=g, dtype=torch.float64)
    t.set(torch.arange(20000), vals)
    idx = torch.tensor([5, 19999, 5, 1234])
    t.set(idx, torch.tensor([7.0, 0.5, 9.0, 0.0]))  # a duplicate index: the last write wins
    expected = vals.clone()
    expected[[5, 19999, 1234]] = torch.tensor([9.0, 0.5, 0.0], dtype=torch.float64)
    assert t.total.item() == pytest.approx(expected.sum().item(), rel=1e-12)
    before = [lvl.clone() for lvl in t.levels]
    t.rebuild()
    for a, b in zip(before, t.levels):
        assert torch.allclose(a, b, rtol=1e-12, atol=0)


def _filled(priorities, alpha=1.0):
    n = len(priorities)
    r = PrioritizedReplay(n, (1,), alpha=alpha, eps=0.0)
    r.add(torch.arange(n, dtype=torch.float32).view(n, 1), torch.zeros(n), torch.zeros(n),
          torch.zeros(n, 1), torch.ones(n))
    # td errors equal to the wanted priorities (eps = 0): p = |δ|^α
    r.update_priorities(torch.arange(n), torch.tensor(priorities, dtype=torch.float64))
    return r


def test_sampling_frequencies_match_priority_proportions():
    pri = [1.0, 2.0, 3.0, 4.0, 10.0]
    r = _filled(pri, alpha=0.5)
    p = torch.tensor(pri) ** 0.5
    expected = p / p.sum()
    assert torch.allclose(r.probabilities().float(), expected, atol=1e-7)
    g = torch.Generator().manual_seed(1)
    n_draws = 0
    counts = torch.zeros(5)
    for _ in range(20):
        idx, _, _ = r.sample(10000, beta=0.4, generator=g)
        counts += torch.bincount(idx, minlength=5).float()
        n_draws += 10000
    freq = counts / n_draws
    # binomial standard error at 200k draws is < 0.0012; stratification only shrinks it
    assert torch.allclose(freq, expected, atol=0.004), (freq, expected)


def test_importance_weights_by_hand():
    # priorities 1,2,3,4 with α = 1: P = .1,.2,.3,.4; N = 4; β = 0.5
    r = _filled([1.0, 2.0, 3.0, 4.0], alpha=1.0)
    # 10 strata of width 1 over the total 10: leaves 0,1,1,2,2,2,3,3,3,3 whatever the uniforms
    idx, batch, w = r.sample(10, beta=0.5, generator=torch.Generator().manual_seed(0))
    assert idx.tolist() == [0, 1, 1, 2, 2, 2, 3, 3, 3, 3]
    assert batch["obs"].view(-1).tolist() == [0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0, 3.0, 3.0, 3.0]
    raw = [(4 * P) ** -0.5 for P in (0.1, 0.2, 0.2, 0.3, 0.3, 0.3, 0.4, 0.4, 0.4, 0.4)]
    expected = [x / max(raw) for x in raw]  # 1, 1/sqrt2, .., 1/sqrt3, .., 1/2
    assert w.tolist() == pytest.approx(expected, rel=1e-6)
    assert expected[1] == pytest.approx(1 / math.sqrt(2)) and expected[-1] == pytest.approx(0.5)
    _, _, w1 = r.sample(10, beta=1.0)
    assert w1.tolist() == pytest.approx([(1 / P) / 10 for P in (0.1, 0.2, 0.2, 0.3, 0.3, 0.3, 0.4, 0.4, 0.4, 0.4)], rel=1e-6)
    _, _, w0 = r.sample(10, beta=0.0)
    assert w0.tolist() == [1.0] * 10


def test_priorities_from_td_errors_and_new_transitions_enter_at_the_max():
    r = PrioritizedReplay(8, (2,), alpha=0.6, eps=0.01)
    r.add(torch.zeros(3, 2), torch.zeros(3), torch.zeros(3), torch.zeros(3, 2), torch.ones(3))
    assert r.tree.leaves[:3].tolist() == [1.0, 1.0, 1.0]
    r.update_priorities(torch.tensor([0, 2]), torch.tensor([-3.0, 0.5]))
    assert r.tree.leaves[0].item() == pytest.approx(3.01**0.6)
    assert r.tree.leaves[2].item() == pytest.approx(0.51**0.6)
    r.add(torch.zeros(1, 2), torch.zeros(1), torch.zeros(1), torch.zeros(1, 2), torch.ones(1))
    assert r.tree.leaves[3].item() == pytest.approx(3.01**0.6)  # the largest so far
    assert r.tree.total.item() == pytest.approx(2 * 3.01**0.6 + 1.0 + 0.51**0.6)


def test_ring_overwrites_the_oldest_and_state_round_trips():
    r = PrioritizedReplay(5, (1,), alpha=1.0, eps=0.0)
    for start in (0, 4):
        n = 4 if start == 0 else 3
        x = torch.arange(start, start + n, dtype=torch.float32).view(n, 1)
        r.add(x, torch.arange(n), x.view(-1), x, torch.ones(n))
    assert (r.pos, r.size) == (2, 5)
    assert r.obs.view(-1).tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    r.update_priorities(torch.tensor([1, 3]), torch.tensor([2.0, 7.0]))
    r2 = PrioritizedReplay(5, (1,), alpha=1.0, eps=0.0)
    r2.load_state_dict(r.state_dict())
    assert (r2.pos, r2.size, r2.max_priority.item()) == (2, 5, 7.0)
    assert torch.equal(r2.obs, r.obs) and torch.equal(r2.action, r.action)
    assert torch.equal(r2.tree.leaves, r.tree.leaves) and r2.tree.total.item() == r.tree.total.item()
    with pytest.raises(ValueError):
        PrioritizedReplay(6, (1,)).load_state_dict(r.state_dict())


def test_state_dict_saves_only_the_filled_part():
    r = PrioritizedReplay(20000, (3, 16, 16))
    r.add(torch.ones(2, 3, 16, 16), torch.zeros(2), torch.zeros(2), torch.ones(2, 3, 16, 16), torch.ones(2))
    st = r.state_dict()
    assert st["obs"].shape == (2, 3, 16, 16)
    assert st["obs"].untyped_storage().nbytes() == 2 * 3 * 16 * 16 * 4  # a copy, not a view of the ring
