"""``gdm-train`` end to end: outputs, resume, Ctrl-C, bad input (exit 2, one line)."""

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch

from gdm_edge.cli import run
from gdm_edge.config import build, load_toml
from gdm_edge.errors import InputFileError
from train.checkpoint import load_model, training_progress
from train.train_cli import human
from train.train_config import TrainConfig
from train.qpolicy import TorchQPolicy
from train.train_cli import main

TINY = ["--grid-size", "10", "--budget", "12", "--no-progress", "--threads", "1"]
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    p.write_text("batch_size = 8\nlearning_starts = 8\ncheckpoint_every = 2\ntarget_update_episodes = 2\n"
                 "[qnet]\nconv1_channels = 4\nconv2_channels = 8\nhidden = [16]\npadding = 0\n")
    return p


class Result(NamedTuple):
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def gdm_train(capsys):
    """gdm-train in this process (a subprocess per call cost ~3-7 s of imports); the console
    script and the Ctrl-C signal path keep their own subprocess tests below."""
    def call(*args: str) -> Result:
        capsys.readouterr()
        code = run(main, list(args), "gdm-train")
        out, err = capsys.readouterr()
        return Result(code, out, err)
    return call


def test_a_captured_stderr_gets_the_progress_bar_s_final_line_once_and_a_terminal_a_live_bar(tiny_config, tmp_path):
    """``gdm-train ... 2>log`` had every redraw of the bar in the log (tqdm's carriage returns) and the final
    line twice: the last update's, then close's, the set_postfix figures changed between them."""
    import io

    p = subprocess.run([sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(tmp_path / "run"),
                        "--episodes", "6", "--config", str(tiny_config), "--grid-size", "10", "--budget", "12",
                        "--threads", "1"], capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert b"\r" not in p.stderr, p.stderr  # a log's lines, each ended by a newline
    bars = [ln for ln in p.stderr.split(b"\n") if ln.startswith(b"train:")]
    # the start, then (a minute apart; this run takes seconds) none, then the final line, once
    assert len(bars) == 2 and b"0/6" in bars[0] and b"6/6" in bars[1] and b"R=" in bars[1], p.stderr
    from gdm_edge.cli import progress_bar

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    bar = progress_bar(total=3, desc="train", file=term, mininterval=0)
    for _ in range(3):
        bar.update(1)
    bar.close()
    assert term.getvalue().count("\r") >= 4  # drawn at the start, at each update and at close


def test_a_captured_progress_bar_writes_a_line_at_most_every_log_every_s_and_the_final_one_once(monkeypatch):
    """A log of a long training says how far it got: a line per LOG_EVERY_S, not only one at the end."""
    import io

    import types

    import gdm_edge.cli as cli

    clock = [0.0]
    # the module's clock alone: the process's time.monotonic is every thread's (pytest-xdist's too)
    monkeypatch.setattr(cli, "time", types.SimpleNamespace(monotonic=lambda: clock[0]))
    log_file = io.StringIO()
    bar = cli.progress_bar(total=10, desc="train", unit="ep", file=log_file, mininterval=0, leave=False)
    for i in range(10):
        clock[0] += 25.0  # a line at most every 60 s: at 75, 150 and 225 s (the 250 s, final one is close's)
        bar.update(1)
        bar.set_postfix(R=i)  # a redraw at every call, on a terminal
    bar.close()
    lines = log_file.getvalue().split("\n")
    assert lines[-1] == "" and "\r" not in log_file.getvalue()
    assert [ln.split("|")[2].split()[0] for ln in lines[:-1]] == ["0/10", "3/10", "6/10", "9/10", "10/10"], lines
    assert "R=9" in lines[-2]


def read_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_tiny_run_writes_every_output(tmp_path, tiny_config, gdm_train):
    out = tmp_path / "run"
    r = gdm_train("--gas", "neutral,A", "--episodes", "4", "--seed", "3", "--out", str(out),
                  "--config", str(tiny_config), "--mean-weight", "0.5", "--json", *TINY)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for k in ("episodes", "env_steps", "env_steps_per_s", "wall_s", "reward", "unique_cells", "mse", "uncertainty"):
        assert k in res
    assert res["episodes"] == 4 and res["env_steps"] == 4 * 12 and res["interrupted"] is False
    rows = read_csv(out / "metrics.csv")  # the summary is the mean of the episodes there are (4, not "100")
    assert res["summary_episodes"] == 4
    assert res["reward"] == pytest.approx(np.mean([float(r["reward"]) for r in rows]))
    assert "last 4 episodes: reward" in human(res)
    for name in ("model.pt", "config.toml", "metrics.csv", "training.png", "checkpoint.pt"):
        assert (out / name).is_file(), name
    rows = read_csv(out / "metrics.csv")
    assert [int(x["episode"]) for x in rows] == [0, 1, 2, 3]
    columns = {"reward", "unique_cells", "mse", "uncertainty", "epsilon", "loss", "wall_s"}
    assert set(rows[0]) >= columns
    assert {x["gas"] for x in rows} <= {"neutral", "very_unstable"}
    assert float(rows[0]["epsilon"]) == pytest.approx(0.9)
    assert res["unique_cells"] == pytest.approx(sum(float(x["unique_cells"]) for x in rows) / 4)
    # the resolved config rebuilds to what ran, flags and file included
    cfg = build(TrainConfig, load_toml(out / "config.toml"))
    assert (cfg.gas, cfg.episodes, cfg.seed, cfg.env.grid_size, cfg.env.budget, cfg.batch_size, cfg.env.gp.mean_weight) == (
        "neutral,A", 4, 3, 10, 12, 8, 0.5)
    # model.pt: plain data under weights_only, and a policy gdm-eval can load
    raw = torch.load(out / "model.pt", weights_only=True)
    assert raw["meta"]["grid_size"] == 10 and raw["meta"]["gases"] == ["neutral", "very_unstable"]
    net, env_cfg, _ = load_model(out / "model.pt", grid_size=10)
    # the training state beside it, given where a model goes (gdm-export, gdm-eval): pointed to model.pt
    with pytest.raises(InputFileError, match=r"a gdm-train training state \(for --resume\), not a model: use "
                                             r"the model.pt beside it"):
        load_model(out / "checkpoint.pt")
    assert env_cfg == cfg.env and net.config == cfg.qnet
    pol = TorchQPolicy.load(out / "model.pt")
    assert pol.env_config() == cfg.env


def test_stop_and_resume_equals_a_straight_run(tmp_path, tiny_config, gdm_train):
    common = ["--episodes", "4", "--config", str(tiny_config), "--json", *TINY]
    a, b = tmp_path / "a", tmp_path / "b"
    assert gdm_train("--out", str(a), *common).returncode == 0
    r1 = gdm_train("--out", str(b), "--stop-after", "2", *common)
    assert r1.returncode == 0, r1.stderr
    assert json.loads(r1.stdout)["episodes"] == 2
    r2 = gdm_train("--out", str(b), "--resume", *common)
    assert r2.returncode == 0, r2.stderr
    assert json.loads(r2.stdout)["episodes"] == 4
    assert [int(x["episode"]) for x in read_csv(b / "metrics.csv")] == [0, 1, 2, 3]
    sa = torch.load(a / "model.pt", weights_only=True)["state_dict"]
    sb = torch.load(b / "model.pt", weights_only=True)["state_dict"]
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    ra, rb = read_csv(a / "metrics.csv"), read_csv(b / "metrics.csv")
    assert [x["reward"] for x in ra] == [x["reward"] for x in rb]
    # resuming a finished run re-reads it: its checkpoint and model are not written again
    stamps = {f: (b / f).stat().st_mtime_ns for f in ("checkpoint.pt", "model.pt")}
    r_again = gdm_train("--out", str(b), "--resume", *common)
    assert r_again.returncode == 0, r_again.stderr
    assert json.loads(r_again.stdout)["episodes"] == 4
    assert {f: (b / f).stat().st_mtime_ns for f in stamps} == stamps
    # --resume may extend the run
    r3 = gdm_train("--out", str(b), "--resume", "--episodes", "5", *common[2:])
    assert r3.returncode == 0, r3.stderr
    assert json.loads(r3.stdout)["episodes"] == 5


def test_model_pt_names_the_hosts_it_trained_on_and_a_resume_elsewhere_warns(tmp_path, tiny_config, gdm_train, caplog):
    """model.pt lists each host a run trained on (CPU, torch, threads: what fixes its float trajectory); a
    resume on the same host adds none, one with other threads or on another CPU adds one and warns."""
    import platform

    common = ["--episodes", "4", "--config", str(tiny_config), "--json", *TINY]
    out = tmp_path / "h"
    assert gdm_train("--out", str(out), "--stop-after", "2", *common).returncode == 0
    hosts = torch.load(out / "model.pt", weights_only=True)["config"]["hosts"]
    assert len(hosts) == 1
    h = hosts[0]
    assert (h["threads"], h["torch"], h["cores"], h["machine"], h["device"]) == (
        1, torch.__version__, os.cpu_count(), platform.machine(), "cpu")
    assert h["cpu_isa"] == str(torch.backends.cpu.get_cpu_capability())  # no MKL/oneDNN cap in the test's env
    if Path("/proc/cpuinfo").is_file():  # Linux x86: the kernel's own "model name" line
        names = [ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                 if ln.startswith("model name")]
        if names:
            assert h["cpu"] == names[0]
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        assert gdm_train("--out", str(out), "--resume", "--episodes", "3", *common[2:]).returncode == 0
        assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
        assert torch.load(out / "model.pt", weights_only=True)["config"]["hosts"] == hosts
        caplog.clear()
        r = gdm_train("--out", str(out), "--resume", *common, "--threads", "2")  # the later flag wins
        assert r.returncode == 0, r.stderr
        warned = " ".join(rec.getMessage() for rec in caplog.records if rec.levelno == logging.WARNING)
        assert "threads 1 -> 2" in warned and "cpu " not in warned
    hosts2 = torch.load(out / "model.pt", weights_only=True)["config"]["hosts"]
    assert [x["threads"] for x in hosts2] == [1, 2] and hosts2[0] == h
    # a checkpoint written on another CPU: its resume names the change of CPU
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    ckpt["state"]["hosts"][-1]["cpu"] = "Some Other CPU"
    torch.save(ckpt, out / "checkpoint.pt")
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        assert gdm_train("--out", str(out), "--resume", "--episodes", "5", *common[2:], "--threads", "2").returncode == 0
        warned = " ".join(rec.getMessage() for rec in caplog.records if rec.levelno == logging.WARNING)
    assert f"cpu Some Other CPU -> {h['cpu']}" in warned and "threads" not in warned
    assert [x["cpu"] for x in torch.load(out / "model.pt", weights_only=True)["config"]["hosts"]][-2:] == [
        "Some Other CPU", h["cpu"]]
    # a checkpoint from before hosts were recorded: the first stretch is "not recorded", and nothing to warn about
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    del ckpt["state"]["hosts"]
    torch.save(ckpt, out / "checkpoint.pt")
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        assert gdm_train("--out", str(out), "--resume", "--episodes", "6", *common[2:]).returncode == 0
        assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    old = torch.load(out / "model.pt", weights_only=True)["config"]["hosts"]
    assert old[0] == {"cpu": "not recorded"} and old[1]["threads"] == 1 and len(old) == 2


def test_a_host_record_names_the_kernels_instruction_set_and_its_caps(monkeypatch):
    """"AMD EPYC" names a Zen 3 (AVX2) and a Zen 4 (AVX-512) alike, and the two round differently: the host
    record holds torch's kernel capability and any MKL/oneDNN cap; a change of it is a change of trajectory,
    and a record from before the field (no ``cpu_isa``) is compared on the rest only."""
    from train.provenance import ISA_PINS, cpu_isa, host_info, trajectory_differences

    for k in ISA_PINS:
        monkeypatch.delenv(k, raising=False)
    isa = str(torch.backends.cpu.get_cpu_capability())
    assert cpu_isa() == isa
    monkeypatch.setenv("MKL_ENABLE_INSTRUCTIONS", "AVX2")
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert cpu_isa() == f"{isa} (MKL_ENABLE_INSTRUCTIONS=AVX2, ONEDNN_MAX_CPU_ISA=AVX2)"
    here = host_info(1)
    assert here["cpu_isa"] == cpu_isa()
    assert trajectory_differences({**here, "cpu_isa": "AVX2"}, here) == [f"cpu_isa AVX2 -> {cpu_isa()}"]
    older = {k: v for k, v in here.items() if k != "cpu_isa"}
    assert trajectory_differences(older, here) == []
    assert trajectory_differences({**older, "threads": 2}, here) == ["threads 2 -> 1"]


def test_json_names_the_threads_that_trained_the_run_and_a_resume_that_trains_nothing_changes_none(
        tmp_path, tiny_config, gdm_train, caplog):
    """``threads`` in --json: the thread counts of the stretches that trained the run.  A resume of a
    finished run (how gdm-experiment --no-train re-reads one, with ``--threads 1``) trained nothing: it
    reports the run's own threads, leaves its config.toml as it was and warns of no host change."""
    common = ["--episodes", "2", "--config", str(tiny_config), "--json", *TINY]
    out = tmp_path / "t"
    r = gdm_train("--out", str(out), *common, "--threads", "2")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["threads"] == [2]
    written = (out / "config.toml").read_text()
    assert "threads = 2" in written
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        r = gdm_train("--out", str(out), "--resume", *common)  # TINY's --threads 1, nothing left to train
        assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["threads"] == [2] and json.loads(r.stdout)["episodes"] == 2
    assert (out / "config.toml").read_text() == written
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        r = gdm_train("--out", str(out), "--resume", "--episodes", "3", *common[2:])  # one more episode, 1 thread
        assert "threads 2 -> 1" in " ".join(rec.getMessage() for rec in caplog.records)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["threads"] == [1, 2]
    assert "threads = 1" in (out / "config.toml").read_text()


def test_validation_makes_model_pt_the_best_snapshot_and_survives_a_resume(tmp_path, tiny_config, gdm_train):
    common = ["--episodes", "6", "--config", str(tiny_config), "--validate-every", "2", "--json", *TINY]
    a, b = tmp_path / "a", tmp_path / "b"
    ra = gdm_train("--out", str(a), *common)
    assert ra.returncode == 0, ra.stderr
    res = json.loads(ra.stdout)
    rows = read_csv(a / "validation.csv")
    assert [int(x["episode"]) for x in rows] == [2, 4, 6]
    best = min(rows, key=lambda x: float(x["mse"]))
    assert res["selected"]["episode"] == int(best["episode"]) == int(rows[-1]["best_episode"])
    ckpt = torch.load(a / "model.pt", weights_only=True)
    assert ckpt["config"]["selected"]["episode"] == int(best["episode"])
    assert ckpt["config"]["selected"]["validation_score"] == pytest.approx(float(best["mse"]))
    # stop at 4, resume to 6: the same validation rows and the same model.pt
    assert gdm_train("--out", str(b), "--stop-after", "4", *common).returncode == 0
    rb = gdm_train("--out", str(b), "--resume", *common)
    assert rb.returncode == 0, rb.stderr
    keys = ("episode", "reward", "unique_cells", "mse", "uncertainty", "best_episode")  # all but wall_s
    assert [[x[k] for k in keys] for x in read_csv(b / "validation.csv")] == [[x[k] for k in keys] for x in rows]
    sb = torch.load(b / "model.pt", weights_only=True)["state_dict"]
    for k, v in ckpt["state_dict"].items():
        assert torch.equal(v, sb[k]), k


def test_time_limit_stops_resumably_with_the_last_network_validated(tmp_path, tiny_config, gdm_train):
    """--time-limit: a stop with a checkpoint (exit 0), the network since the last check validated so model.pt
    is the best by then; resumed with --time-limit 0, the run ends exactly where an uncut one ends."""
    common = ["--episodes", "6", "--config", str(tiny_config), "--validate-every", "4", "--json", *TINY]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert gdm_train("--out", str(full), *common).returncode == 0
    r = gdm_train("--out", str(cut), "--time-limit", "1e-6", *common)  # over after the first batch (1 episode)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert (res["episodes"], res["time_limited"], res["interrupted"]) == (1, True, False)
    assert training_progress(cut)[1]["time_limited"] is True  # the checkpoint tells this stop from a Ctrl-C
    assert [int(x["episode"]) for x in read_csv(cut / "validation.csv")] == [1]
    assert torch.load(cut / "model.pt", weights_only=True)["config"]["selected"]["episode"] == 1
    again = gdm_train("--out", str(cut), "--resume", *common)  # the saved limit still holds: one more batch
    assert json.loads(again.stdout)["episodes"] == 2
    r2 = gdm_train("--out", str(cut), "--resume", "--time-limit", "0", *common)
    assert r2.returncode == 0, r2.stderr
    res2 = json.loads(r2.stdout)
    assert (res2["episodes"], res2["time_limited"]) == (6, False)
    assert training_progress(cut)[1]["time_limited"] is False
    keys = ("episode", "reward", "unique_cells", "mse", "uncertainty")
    cut_rows = {int(x["episode"]): [x[k] for k in keys] for x in read_csv(cut / "validation.csv")}
    full_rows = {int(x["episode"]): [x[k] for k in keys] for x in read_csv(full / "validation.csv")}
    assert sorted(cut_rows) == [1, 2, 4, 6] and sorted(full_rows) == [4, 6]
    assert all(cut_rows[e] == full_rows[e] for e in (4, 6))
    a = torch.load(full / "checkpoint.pt", weights_only=True)["state"]["online"]
    b = torch.load(cut / "checkpoint.pt", weights_only=True)["state"]["online"]
    assert all(torch.equal(v, b[k]) for k, v in a.items())


def test_keep_snapshots_writes_each_validated_network(tmp_path, tiny_config, gdm_train):
    """--keep-snapshots: one model.pt-format file per validation check, holding the very network that was
    validated (re-scored on the validation fields it gives the row's MSE), and the kept model is one of them."""
    from train.train_config import VALID_STREAM
    from train.evaluate import evaluate

    cfg_file = tmp_path / "snap.toml"
    cfg_file.write_text(tiny_config.read_text().replace("[qnet]", "validate_episodes = 8\n[qnet]"))
    out = tmp_path / "s"
    r = gdm_train("--out", str(out), "--episodes", "6", "--config", str(cfg_file), "--validate-every", "2",
                  "--keep-snapshots", "--json", *TINY)
    assert r.returncode == 0, r.stderr
    rows = read_csv(out / "validation.csv")
    snaps = sorted((out / "snapshots").iterdir())
    assert [p.name for p in snaps] == ["episode_000002.pt", "episode_000004.pt", "episode_000006.pt"]
    weights = {}
    for p, row in zip(snaps, rows):
        net, env_cfg, ckpt = load_model(p)
        assert ckpt["config"]["validation"]["episode"] == int(row["episode"])
        assert ckpt["config"]["validation"]["mse"] == pytest.approx(float(row["mse"]), rel=1e-12)
        res = evaluate(TorchQPolicy(net, env_cfg, name="v", mask=True), env_cfg, ("neutral",), 8,
                       seed=(VALID_STREAM, 0), batch_size=8, progress=False)
        assert res.summary()["mse"]["mean"] == pytest.approx(float(row["mse"]), rel=1e-9)
        weights[int(row["episode"])] = ckpt["state_dict"]
    kept = torch.load(out / "model.pt", weights_only=True)
    chosen = weights[kept["config"]["selected"]["episode"]]
    assert all(torch.equal(v, chosen[k]) for k, v in kept["state_dict"].items())
    assert build(TrainConfig, load_toml(out / "config.toml")).keep_snapshots is True


def test_gas_reward_norm_weights_are_recorded_in_model_pt(tmp_path, tiny_config, gdm_train):
    from gdm_edge.env import EnvConfig
    from gdm_edge.plume import GAS_NAMES
    from train.dqn import gas_reward_weights

    out = tmp_path / "rn"
    r = gdm_train("--out", str(out), "--episodes", "2", "--gas", "all", "--seed", "4", "--gas-reward-norm", "greedy",
                  "--config", str(tiny_config), *TINY)
    assert r.returncode == 0, r.stderr
    cfg = torch.load(out / "model.pt", weights_only=True)["config"]
    assert cfg["train"]["gas_reward_norm"] == "greedy"
    w = gas_reward_weights(EnvConfig(grid_size=10, budget=12), GAS_NAMES, seed=4)
    assert cfg["gas_reward_weights"] == pytest.approx(w, rel=1e-12) and set(w) == set(GAS_NAMES)
    assert build(TrainConfig, load_toml(out / "config.toml")).gas_reward_norm == "greedy"
    plain = tmp_path / "plain"
    assert gdm_train("--out", str(plain), "--episodes", "2", "--gas", "all", "--config", str(tiny_config),
                     *TINY).returncode == 0
    assert "gas_reward_weights" not in torch.load(plain / "model.pt", weights_only=True)["config"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])  # a scheduler's pre-emption; ssh gone
def test_ctrl_c_writes_a_checkpoint_and_exits_cleanly(tmp_path, tiny_config, gdm_train, sig):
    out = tmp_path / "int"
    cmd = [sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(out), "--episodes", "100000",
           "--config", str(tiny_config), "--json", *TINY]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            m = out / "metrics.csv"
            if m.is_file() and len(m.read_text().splitlines()) >= 3:
                break
            time.sleep(0.2)
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr
    res = json.loads(stdout)
    assert res["interrupted"] is True and 2 <= res["episodes"] < 100000
    assert (out / "checkpoint.pt").is_file() and (out / "model.pt").is_file()
    r = gdm_train("--out", str(out), "--resume", "--episodes", str(res["episodes"] + 1), "--json",
                  "--no-progress")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == res["episodes"] + 1


def _exit(argv, capsys) -> tuple[int, str]:
    code = run(main, argv, "gdm-train")
    err = capsys.readouterr().err.strip().splitlines()
    return code, err[-1] if err else ""


@pytest.mark.parametrize("when", ["after the last batch", "while the outputs are written"])
def test_a_ctrl_c_once_the_last_episode_is_done_stops_nothing_and_exits_0(tmp_path, tiny_config, gdm_train,
                                                                         monkeypatch, when):
    """A Ctrl-C (or gdm-experiment's stop) that lands after the last episode has nothing left to stop: the
    run used to exit 130 ("interrupted", "stopping after the 0 episode(s) in flight"), so gdm-experiment
    took a finished training for an interrupted one; one during the checkpoint or the plot was a
    KeyboardInterrupt there. Now the run ends as an undisturbed one: exit 0, every output written."""
    import train.train_cli as tc
    from train.dqn import Trainer

    def ctrl_c() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + 60  # hang guard: the handler runs at the next bytecode
        while not trainers[0].stop_requested and time.monotonic() < deadline:
            time.sleep(0.01)

    trainers: list = []
    real_train, real_plot = Trainer.train, tc.plot_training

    def train(self, *a, **kw):
        trainers.append(self)
        done = real_train(self, *a, **kw)
        if when == "after the last batch":
            ctrl_c()
        return done

    def plot(*a, **kw):
        if when != "after the last batch":
            ctrl_c()
        return real_plot(*a, **kw)

    real_handler = signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(Trainer, "train", train)
    monkeypatch.setattr(tc, "plot_training", plot)
    out = tmp_path / "t"
    r = gdm_train("--out", str(out), "--episodes", "2", "--config", str(tiny_config), "--json", *TINY)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["interrupted"] is False and res["episodes"] == 2
    assert "continue with" not in r.stderr and "0 episode(s)" not in r.stderr
    assert training_progress(out)[1]["episodes_done"] == 2
    assert (out / "model.pt").is_file() and (out / "training.png").is_file()
    assert signal.getsignal(signal.SIGINT) is real_handler


def test_a_closing_check_a_second_ctrl_c_stopped_is_made_at_the_resume_and_kept(tmp_path, tiny_config, gdm_train,
                                                                                 monkeypatch):
    """Ctrl-C, Ctrl-C during the closing check: exit 130, and the resume makes the check. But a resume that
    trained no episode wrote no checkpoint: the check's row and the snapshot it may choose never reached
    checkpoint.pt or model.pt, and every later resume made the check again."""
    import torch

    from train.dqn import Trainer

    real = Trainer.validate

    def stopped_at_the_end(self):
        if self.episodes_done == 4:  # the closing check: Ctrl-C, Ctrl-C
            self.stop_requested = self.abort_requested = True
        return real(self)

    cfg = tmp_path / "v.toml"
    cfg.write_text(tiny_config.read_text().replace("[qnet]", "validate_every = 2\nvalidate_episodes = 4\n[qnet]"))
    common = ["--out", str(tmp_path / "t"), "--config", str(cfg), "--episodes", "4", "--num-envs", "2", *TINY]
    monkeypatch.setattr(Trainer, "validate", stopped_at_the_end)
    assert gdm_train(*common).returncode == 130
    monkeypatch.setattr(Trainer, "validate", real)

    def kept() -> tuple[list[int], int, int]:
        state = torch.load(tmp_path / "t" / "checkpoint.pt", weights_only=True)["state"]
        model = torch.load(tmp_path / "t" / "model.pt", weights_only=True)["config"]
        rows = [r["episode"] for r in state["validation"]["rows"]]
        return rows, state["validation"]["best"]["episode"], model["selected"]["episode"]

    assert kept()[0] == [2]
    checks = []
    monkeypatch.setattr(Trainer, "validate", lambda self: checks.append(self.episodes_done) or real(self))
    for _ in range(2):
        r = gdm_train(*common, "--resume", "--json")
        assert r.returncode == 0, r.stderr
    assert checks == [4]  # made once, at the first resume, and kept
    rows, best, selected = kept()
    assert rows == [2, 4] and len(read_csv(tmp_path / "t" / "validation.csv")) == 2
    assert selected == best  # model.pt is the snapshot the checks chose, the closing one counted


def test_bad_input_is_exit_2_with_one_line(tmp_path, tiny_config, capsys):
    out = str(tmp_path / "x")
    corrupt = tmp_path / "bad.toml"
    corrupt.write_text("episodes = = 3\n")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("episodez = 3\n")
    starved = tmp_path / "starved.toml"
    starved.write_text("buffer_capacity = 40\nlearning_starts = 100\nbatch_size = 8\n")
    cases = {
        "missing config": (["--config", str(tmp_path / "nope.toml")], "nope.toml"),
        "corrupt config": (["--config", str(corrupt)], "not valid TOML"),
        "unknown field": (["--config", str(unknown)], "episodez"),
        "negative episodes": (["--episodes", "-3"], "-3"),
        "resume without checkpoint": (["--resume"], "checkpoint"),
        "bad gas": (["--gas", "plasma"], "plasma"),
        "negative mean weight": (["--mean-weight", "-1"], "gp.mean_weight"),
        "unknown reward norm": (["--gas-reward-norm", "types"], "gas_reward_norm"),
        # updates would never begin: the replay holds 40 at most (exit 0, loss nan, an untrained model.pt)
        "learning_starts over the replay": (["--config", str(starved), "--episodes", "8"],
                                            "invalid learning_starts 100: expected an integer in 0..40"),
    }
    for name, (argv, needle) in cases.items():
        code, line = _exit(["--out", out, *TINY, *argv], capsys)
        assert code == 2, name
        assert line.startswith("gdm-train: error:") and needle in line, (name, line)


def test_resume_with_another_grid_size_is_refused(tmp_path, tiny_config, capsys):
    out = str(tmp_path / "g")
    assert run(main, ["--out", out, "--episodes", "1", "--config", str(tiny_config), *TINY], "gdm-train") == 0
    capsys.readouterr()
    code, line = _exit(["--out", out, "--resume", "--episodes", "2", "--grid-size", "12", "--no-progress"], capsys)
    assert code == 2 and "grid_size" in line and "12" in line, line
    # a corrupt checkpoint is also bad input
    (tmp_path / "g" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    code, line = _exit(["--out", out, "--resume", "--no-progress"], capsys)
    assert code == 2 and "checkpoint" in line, line


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}


def test_a_resume_that_changes_the_gas_environment_or_network_is_refused_and_keeps_the_run(tmp_path, tiny_config,
                                                                                           capsys):
    """A resume with another --gas, or with --obstacle --gp-mode fixed --budget 40, went on (exit 0, "resumed
    at episode ...") and wrote the new settings into config.toml and model.pt: one training continued as
    another, under the first one's networks and replay. Now it is refused (exit 2, one line naming each
    field and the way to start anew); the schedule may still change."""
    out = tmp_path / "r"
    common = ["--config", str(tiny_config), *TINY]
    assert run(main, ["--out", str(out), "--episodes", "3", "--stop-after", "2", *common], "gdm-train") == 0
    bigger = tmp_path / "bigger.toml"
    bigger.write_text(tiny_config.read_text().replace("hidden = [16]", "hidden = [32]"))
    cases = {
        "gas": ([*common, "--gas", "very_stable"], ['gas "neutral" -> "very_stable"']),
        "env": ([*common, "--obstacle", "--gp-mode", "fixed", "--budget", "40"],
                ['env.budget 12 -> 40, env.gp.mode "fit" -> "fixed", env.obstacle false -> true']),
        "network": (["--config", str(bigger), *TINY], ["qnet.hidden [16] -> [32]"]),
        "reward norm": ([*common, "--gas-reward-norm", "greedy"], ['gas_reward_norm "none" -> "greedy"']),
        "grid": ([*common, "--grid-size", "12"], ["env.grid_size 10 -> 12"]),
    }
    capsys.readouterr()
    before = _files(out)
    for name, (argv, needles) in cases.items():
        code = run(main, ["--out", str(out), "--resume", "--stop-after", "1", *argv], "gdm-train")
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, (name, err)
        assert err[0].startswith(f"gdm-train: error: {out / 'checkpoint.pt'}: a resume keeps the gas"), (name, err)
        assert all(n in err[0] for n in needles) and "--overwrite" in err[0], (name, err)
        assert _files(out) == before, name  # nothing written, nothing lost
    # the schedule may change, and the same gas may be spelt otherwise ("D" is neutral)
    assert run(main, ["--out", str(out), "--resume", "--episodes", "4", "--gas", "D", "--checkpoint-every", "1",
                      *common], "gdm-train") == 0
    assert training_progress(out)[1]["episodes_done"] == 4


def test_a_resume_that_changes_the_seed_or_what_its_validation_checks_mean_is_refused(tmp_path, tiny_config, capsys):
    """A resume with another --seed went on in another run's streams of training and validation fields (and
    gas_reward_norm's reward scales); one with another validate_episodes or select_by compared its checks'
    scores with the stored best's, made on other fields or by another metric. Now each is refused (exit 2,
    one line naming the field); validate_episodes and select_by stay free where no check is kept."""
    common = ["--config", str(tiny_config), *TINY]
    checked, unchecked = tmp_path / "checked", tmp_path / "unchecked"
    assert run(main, ["--out", str(checked), "--episodes", "4", "--stop-after", "2", "--validate-every", "2",
                      "--seed", "3", *common], "gdm-train") == 0
    assert run(main, ["--out", str(unchecked), "--episodes", "4", "--stop-after", "2", "--seed", "3", *common],
               "gdm-train") == 0
    assert len(read_csv(checked / "validation.csv")) == 1
    other = tmp_path / "other.toml"
    other.write_text("validate_episodes = 7\nselect_by = \"reward\"\n" + tiny_config.read_text())
    cases = {
        "seed": (checked, [*common, "--seed", "4"], ["seed 3 -> 4"]),
        "seed, no checks": (unchecked, [*common, "--seed", "4"], ["seed 3 -> 4"]),
        "checks": (checked, ["--config", str(other), *TINY], ['select_by "mse" -> "reward"', "validate_episodes 200 -> 7"]),
    }
    capsys.readouterr()
    for name, (out, argv, needles) in cases.items():
        before = _files(out)
        code = run(main, ["--out", str(out), "--resume", "--stop-after", "1", *argv], "gdm-train")
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, (name, err)
        assert err[0].startswith(f"gdm-train: error: {out / 'checkpoint.pt'}: a resume keeps the gas"), (name, err)
        assert all(n in err[0] for n in needles) and "--overwrite" in err[0], (name, err)
        assert _files(out) == before, name
    # no check to keep: the first checks of a resume that turns validation on may use any episodes and metric
    assert run(main, ["--out", str(unchecked), "--resume", "--validate-every", "2", "--config", str(other), *TINY],
               "gdm-train") == 0
    assert [int(r["episode"]) for r in read_csv(unchecked / "validation.csv")] == [2, 4]  # the first one due at once
    assert load_toml(unchecked / "config.toml")["select_by"] == "reward"
    # the checks kept, the same settings resume
    assert run(main, ["--out", str(checked), "--resume", *common], "gdm-train") == 0
    assert [int(r["episode"]) for r in read_csv(checked / "validation.csv")] == [2, 4]


def test_a_device_torch_has_not_is_refused_before_anything_is_written(tmp_path, tiny_config, capsys, monkeypatch):
    """``--device cuda`` on a torch without CUDA was refused (exit 2) only once config.toml was written: a
    fresh run left DIR/config.toml and run.lock, a resume rewrote config.toml to say cuda. Now the device
    (with the trainer) comes first: the refused run leaves nothing, the resumed one its files as they were."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "t10"
    common = ["--config", str(tiny_config), *TINY]
    code, line = _exit(["--out", str(out), "--device", "cuda", "--episodes", "1", *common], capsys)
    assert code == 2 and "invalid device 'cuda'" in line, line
    assert not out.exists()
    assert run(main, ["--out", str(out), "--episodes", "2", "--stop-after", "1", *common], "gdm-train") == 0
    before = _files(out)
    code, line = _exit(["--out", str(out), "--resume", "--device", "cuda", *common], capsys)
    assert code == 2 and "invalid device 'cuda'" in line, line
    assert _files(out) == before


def test_a_fresh_run_into_a_training_is_refused_and_keeps_it(tmp_path, tiny_config, capsys):
    out = tmp_path / "t"
    assert run(main, ["--out", str(out), "--episodes", "2", "--config", str(tiny_config), *TINY], "gdm-train") == 0
    capsys.readouterr()
    before = _files(out)
    code, line = _exit(["--out", str(out), "--episodes", "3", "--config", str(tiny_config), *TINY], capsys)
    assert code == 2
    assert line == (f"gdm-train: error: {out}: holds a training checkpointed at episode 2 of 2; continue it with "
                    "--resume, start over with --overwrite, or pass another --out")
    assert _files(out) == before  # nothing lost
    (out / "checkpoint.pt").unlink()  # a model and metrics, no checkpoint: still a training's
    code, line = _exit(["--out", str(out), "--episodes", "3", "--config", str(tiny_config), *TINY], capsys)
    assert code == 2 and "holds a training's model.pt, metrics.csv;" in line, line
    assert run(main, ["--out", str(out), "--episodes", "3", "--overwrite", "--config", str(tiny_config), *TINY],
               "gdm-train") == 0
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 3  # started over: 3 episodes


def test_overwrite_removes_the_old_training_first_so_a_resume_cannot_go_on_from_it(tmp_path, tiny_config, gdm_train):
    """``--overwrite`` rewrote config.toml and metrics.csv at its start and left the old checkpoint.pt, model.pt,
    validation.csv, training.png and snapshots/ until its own first checkpoint: stopped before that, a
    ``--resume`` went on from the old checkpoint under the new config.toml (exit 0), two trainings mixed. Now
    they are removed once the start-up checks pass; here the new run diverges before its first checkpoint."""
    out = tmp_path / "o"
    checked = tmp_path / "checked.toml"
    checked.write_text(tiny_config.read_text().replace("[qnet]", "validate_episodes = 4\n[qnet]"))
    assert gdm_train("--out", str(out), "--episodes", "2", "--config", str(checked), "--validate-every", "1",
                     "--keep-snapshots", *TINY).returncode == 0
    old = ("checkpoint.pt", "model.pt", "validation.csv", "training.png", "snapshots")
    assert all((out / n).exists() for n in old)
    diverging = tmp_path / "diverging.toml"
    diverging.write_text("lr = 1e6\n" + tiny_config.read_text().replace("checkpoint_every = 2", "checkpoint_every = 100"))
    r = gdm_train("--out", str(out), "--overwrite", "--episodes", "8", "--config", str(diverging), *TINY)
    assert r.returncode == 1 and "no checkpoint was written" in r.stderr, r.stderr
    assert not [n for n in old if (out / n).exists()], sorted(p.name for p in out.iterdir())
    assert "lr = 1000000.0" in (out / "config.toml").read_text()  # the new run's
    r = gdm_train("--out", str(out), "--resume", *TINY)
    assert r.returncode == 2 and "no training checkpoint to resume from" in r.stderr, r.stderr


def test_resume_with_overwrite_is_refused_at_once(tmp_path, tiny_config, gdm_train, capsys):
    """``--resume --overwrite`` resumed (--overwrite ignored), and a refused resume then said "start a new
    training there with --overwrite": now the pair is refused before anything is read or written, exit 2."""
    out = tmp_path / "ro"
    assert gdm_train("--out", str(out), "--episodes", "2", "--config", str(tiny_config), *TINY).returncode == 0
    before = _files(out)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        run(main, ["--out", str(out), "--resume", "--overwrite", *TINY], "gdm-train")
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err == ["gdm-train: error: argument --overwrite: not allowed with argument --resume"]
    assert _files(out) == before


def test_a_stop_after_inside_a_batch_stops_at_its_end_and_resumes_bit_for_bit(tmp_path, tiny_config, gdm_train,
                                                                               caplog):
    """``--stop-after 2`` with 4 episodes a batch played a batch of 2 (other episodes together than the uncut run's
    batch of 4), so the resume was not the uninterrupted run. Now the stop is at the end of the batch, and says so."""
    common = ["--episodes", "8", "--num-envs", "4", "--config", str(tiny_config), "--json", *TINY]
    a, b = tmp_path / "a", tmp_path / "b"
    assert gdm_train("--out", str(a), *common).returncode == 0
    with caplog.at_level(logging.INFO, logger="train.train_cli"):
        r = gdm_train("--out", str(b), "--stop-after", "2", *common)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 4
    assert "--stop-after 2: stopping after 4 episodes, the whole batches of 4 (num_envs)" in caplog.text
    assert gdm_train("--out", str(b), "--resume", *common).returncode == 0
    sa = torch.load(a / "model.pt", weights_only=True)["state_dict"]
    sb = torch.load(b / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(v, sb[k]) for k, v in sa.items())
    assert [x["reward"] for x in read_csv(a / "metrics.csv")] == [x["reward"] for x in read_csv(b / "metrics.csv")]


def test_a_resume_of_a_finished_run_writes_nothing_whatever_its_validation_flag(tmp_path, tiny_config, gdm_train):
    """A no-op ``--resume --validate-every 0`` of a finished, validated run removed its validation.csv (and
    rewrote metrics.csv and training.png); its summary lost the selected snapshot, and a model.pt written again
    (one gdm-experiment removed) was the last network, not the one the checks chose. Now it writes nothing."""
    out = tmp_path / "f"
    checked = tmp_path / "checked.toml"
    checked.write_text(tiny_config.read_text().replace("[qnet]", "validate_episodes = 4\n[qnet]"))
    r = gdm_train("--out", str(out), "--episodes", "3", "--config", str(checked), "--validate-every", "1", "--json",
                  *TINY)
    assert r.returncode == 0, r.stderr
    selected = json.loads(r.stdout)["selected"]
    stamps = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir() if p.name != "run.lock"}
    assert "validation.csv" in stamps
    for flags in ([], ["--validate-every", "0"]):
        r = gdm_train("--out", str(out), "--resume", "--json", *flags, *TINY)
        assert r.returncode == 0, (flags, r.stderr)
        assert json.loads(r.stdout)["selected"] == selected, flags
        assert {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in out.iterdir() if p.name != "run.lock"} == stamps
    kept = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    (out / "model.pt").unlink()
    assert gdm_train("--out", str(out), "--resume", "--validate-every", "0", *TINY).returncode == 0
    again = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(v, again[k]) for k, v in kept.items())
    assert (out / "validation.csv").read_bytes() == stamps["validation.csv"][1]


def test_the_console_script_maps_bad_input_to_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(tmp_path / "y"),
                        "--episodes", "-1"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    # a hang guard, not a time bound: one failure in a heavily loaded full run (2026-12-19) left no message,
    # so the assertions now carry the process's output
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert r.stderr.strip().count("\n") == 0 and "--episodes" in r.stderr, r.stderr[-2000:]


def test_rolling_mean_is_the_trailing_mean_shorter_at_the_start():
    """training.png and the experiment's Fig. 3/6 draw the same rolling mean; checked against a
    loop of exact sums (math.fsum), not against the formula itself."""
    import math

    import numpy as np

    from train.train_cli import rolling_mean

    assert rolling_mean([1, 2, 3, 4, 5], 2).tolist() == [1.0, 1.5, 2.5, 3.5, 4.5]
    x = np.random.default_rng(0).normal(10.0, 30.0, 3000)
    want = [math.fsum(x[max(0, i - 999):i + 1]) / (i + 1 - max(0, i - 999)) for i in range(len(x))]
    got = rolling_mean(x, 1000)
    assert np.allclose(got, want, rtol=0, atol=1e-9)
    assert got[999] != got[1000]  # the window slides past 1000
