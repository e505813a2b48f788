"""Fixtures shared by several test modules."""

import os
import signal

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Two workers share the cores (pyproject's addopts: -n 2) with the commands they start. OpenMP's idle
    # threads spin for a core another process holds: an evaluation taking 0.4 s alone took 1.9 s beside a
    # second one, 0.7 s with PASSIVE (they sleep). Read when torch loads, here and in every command started.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from gdm_edge.env import EnvConfig  # noqa: E402
from gdm_edge.meta import make_meta  # noqa: E402
from train.qnet import QNet  # noqa: E402
from train.train_config import QNetConfig  # noqa: E402

# A suite started in the background with no job control (`python -m pytest &` in a script) has SIGINT
# ignored, and every command a test starts inherits that. The tests that press Ctrl-C on a command (or
# on this process, with _thread.interrupt_main, which then does nothing) saw it ignored: 7 failed, and
# one waited for a 100000-episode training. A terminal's Ctrl-C reaches a foreground command, whose
# SIGINT is not ignored; so restore that here. The tests of a command started with SIGINT ignored
# ignore it in that command alone (preexec_fn).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def one_torch_thread_per_worker():
    """The suite runs in pytest-xdist workers (pyproject's addopts: -n 2), a process each. torch's intra-op
    threads default to one per core, and their spin-waits for a core the other worker holds made a 4 s
    in-process evaluation take 84 s: one thread per worker, before each test (an in-process gdm-train
    --threads 2 sets the process's count and leaves it). The commands the tests start set their own."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory):
    """A small untrained Q-network for the default 16×16 grid, exported with its metadata
    (seeded: the same weights every run), with gdm-export's parity proof on real episodes' states, as
    gdm-fly expects of a model. For flights whose policy quality does not matter."""
    torch.manual_seed(4)
    net = QNet(16, QNetConfig(conv1_channels=8, conv2_channels=8, hidden=(32,), padding=0))
    return export_proven(net, EnvConfig(), tmp_path_factory.mktemp("tiny_onnx") / "m.onnx")


def export_proven(net, env_config, path, gases=("neutral",)):
    """``net`` exported to ``path`` as gdm-export writes it: with its metadata and a parity proof on real
    episodes' states (gdm-fly warns of a model without one)."""
    from export.exporter import episode_states, export_onnx, parity, with_parity
    from gdm_edge.policy import Policy

    raw = export_onnx(net, make_meta(env_config, list(gases)), path.with_name(path.stem + ".raw.onnx"))
    par = parity(net, Policy.load(raw), episode_states(net, env_config, gases, 1000, 0))
    assert par.max_abs_diff <= 1e-4 and par.argmax_agreement == 1.0, par
    with_parity(raw, path, {"states": par.states, "max_abs_diff": par.max_abs_diff,
                            "argmax_agreement": par.argmax_agreement, "source": "test"})
    raw.unlink()
    return path


@pytest.fixture(scope="session")
def snapshot_run(tmp_path_factory):
    """A two-episode all-types training of the default grid that validated (6 episodes) and kept its
    network after each episode: DIR/snapshots/episode_00000{1,2}.pt beside validation.csv."""
    from train.train_cli import main as train_main

    d = tmp_path_factory.mktemp("snapshot_run")
    cfg = d / "t.toml"
    cfg.write_text("episodes = 2\nvalidate_every = 1\nvalidate_episodes = 6\nkeep_snapshots = true\n"
                   "updates_per_step = 0.25\nlearning_starts = 8\nbatch_size = 8\n")
    run = d / "run"
    assert train_main(["--config", str(cfg), "--gas", "all", "--out", str(run), "--seed", "4", "--no-progress"]) == 0
    return run
