"""gdm-experiment: the smoke pipeline end to end, resumability, and the Ray engine (issue 7)."""

import contextlib
import hashlib
import json
import os
import statistics
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gdm_edge.plume import GAS_NAMES
from gdm_edge.errors import ConfigError, InputFileError
from train.experiment import (MODEL_DIGEST, TASK_CODE, Cache, ExperimentConfig, Schedule, parse_seeds, plan, run_local, run_task,
                              task_id, task_key, trained_only, trainings_progress, trainings_time_left)
from train.experiment import main as experiment_main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "train" / "configs" / "experiment_smoke.toml"
# The tests of the smoke run share it (a minute's work): under pytest-xdist, one worker runs them all
SMOKE_GROUP = pytest.mark.xdist_group("smoke")
# The tests that start a local Ray instance, one at a time: `--address auto` connects to any Ray it finds
# running on the machine, the other worker's too
RAY_GROUP = pytest.mark.xdist_group("ray")


def gdm_experiment(*args):
    return subprocess.run([sys.executable, "-c", "from train.experiment import cli; cli()", *args],
                          capture_output=True, text=True, timeout=1200)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads(p.stdout)


@SMOKE_GROUP
def test_smoke_experiment_produces_every_table_and_figure(smoke):
    out, summary = smoke
    results = json.loads((out / "results.json").read_text())
    cfg = ExperimentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in results["config"].items()})
    trains, evals = plan(cfg, out, SMOKE.parent)
    assert len(trains) == 2 * 3 and len(evals) == 2 * 2 * (3 + 4)
    for s in trains + evals:
        assert results["tasks"][task_id(s)]["result"] is not None
    for s in trains:
        d = Path(s["dir"])
        assert (d / "model.pt").is_file() and (d / "metrics.csv").is_file() and (d / "training.png").is_file()
    report = (out / "RESULTS.md").read_text()
    for title in ("Trainings", "episodic reward", "final uncertainty", "unique cells", "final MSE", "baselines", "headline",
                  "Targets"):
        assert report.count(title) >= 2, title  # both environments
    assert "(7.41 ± 0.396)" in report  # the paper's Table III value beside ours
    for f in ("training", "bars", "paths"):
        for env in ("plain", "obstacle"):
            png = out / "figures" / f"{f}_{env}.png"
            assert png.stat().st_size > 5000 and f"figures/{f}_{env}.png" in report
    assert summary["plain"]["n"] == 2 and "min_unique_cells" in summary["obstacle"]
    # the one invocation that did the work is recorded, and reported
    (rec,) = results["invocations"]
    assert rec["outcome"] == "completed" and rec["tasks_done"] == len(trains) + len(evals) and "wall_s" in rec
    assert "Invocations recorded in" in report and f"{len(trains) + len(evals)} tasks finished" in report
    from train.provenance import cpu_isa

    assert rec["cores"] == os.cpu_count() and rec["cpu"] and rec["cpu_isa"] == cpu_isa()
    assert f"UTC, on {rec['cpu']} ({os.cpu_count()} cores, {rec['cpu_isa']})." in report


@SMOKE_GROUP
def test_finished_run_rerenders_without_work_and_resumes_a_lost_task(smoke):
    out, _ = smoke
    pngs = sorted((out / "figures").glob("*.png"))
    drawn = {f.name: f.stat().st_mtime_ns for f in pngs}
    # a re-render imports neither torch nor matplotlib (most of its time, when it did): modules at exit
    p = subprocess.run([sys.executable, "-c", "import atexit, sys; atexit.register(lambda: sys.stderr.write("
                        "'\\nLOADED ' + ' '.join(m for m in ('torch', 'matplotlib') if m in sys.modules) + '\\n')); "
                        "from train.experiment import cli; cli()", str(SMOKE), "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0
    assert p.stderr.splitlines()[-1] == "LOADED ", p.stderr[-2000:]
    assert len(json.loads((out / "results.json").read_text())["invocations"]) == 1  # a re-render is no invocation
    assert {f.name: f.stat().st_mtime_ns for f in pngs} == drawn  # nothing new: no figure drawn again
    victim = out / "tasks" / "eval" / "plain" / "greedy" / "neutral.json"
    before = json.loads(victim.read_text())["result"]["metrics"]
    victim.unlink()
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 1
    assert json.loads(victim.read_text())["result"]["metrics"] == before  # same seeds, same numbers
    # the re-run task is a new result (its wall time): the plain figures are drawn again, not the obstacle's
    again = {f.name: f.stat().st_mtime_ns for f in pngs}
    assert {n for n in drawn if again[n] != drawn[n]} == {"training_plain.png", "bars_plain.png", "paths_plain.png"}
    (out / "figures" / "bars_obstacle.png").unlink()  # a figure gone is drawn again
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--json")
    assert p.returncode == 0 and (out / "figures" / "bars_obstacle.png").stat().st_size > 5000
    first, again = json.loads((out / "results.json").read_text())["invocations"]
    assert first["tasks_done"] == 34 and again["tasks_done"] == 1  # 6 trainings + 28 evaluations, then the lost one


@SMOKE_GROUP
def test_model_differences_reads_model_pt_without_torch_and_falls_back_to_it(smoke, tmp_path, monkeypatch):
    """model_differences reads a model's config with train.model_file (no torch import); a file that reader
    refuses is read by load_checkpoint instead, with the same answer."""
    import shutil

    import torch

    import train.model_file
    from train.experiment import model_differences

    out, _ = smoke
    results = json.loads((out / "results.json").read_text())
    cfg = ExperimentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in results["config"].items()})
    trains, _ = plan(cfg, out, SMOKE.parent)
    assert [model_differences(s) for s in trains] == [[]] * len(trains)
    spec = dict(trains[0], dir=str(tmp_path / "copy"))
    shutil.copytree(trains[0]["dir"], spec["dir"])
    ckpt = torch.load(Path(spec["dir"]) / "model.pt", weights_only=True)
    ckpt["config"]["train"]["lr"] = 0.5
    ckpt["config"]["note"] = torch.Size([2])  # a torch class: the plain reader refuses the file
    torch.save(ckpt, Path(spec["dir"]) / "model.pt")
    with pytest.raises(train.model_file.NotPlain):
        train.model_file.read_model_config(Path(spec["dir"]) / "model.pt")
    assert [d.split(":")[0] for d in model_differences(spec)] == ["lr"]  # read by torch, the edit seen

    def refuse(path):
        raise train.model_file.NotPlain("as if of another layout")

    monkeypatch.setattr(train.model_file, "read_model_config", refuse)
    assert [model_differences(s) for s in trains] == [[]] * len(trains)  # torch's reading agrees


def _paired_compare():
    import importlib.util

    spec = importlib.util.spec_from_file_location("paired_compare", ROOT / "scripts" / "paired_compare.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # importable by name, as its process pool's pickled tasks need
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow  # 11-25 s: a research script's rerun of the smoke grid; the default run stays near 15 min
@SMOKE_GROUP
def test_paired_compare_reruns_the_cached_evaluations_and_pairs_them(smoke, tmp_path):
    """scripts/paired_compare.py re-runs cached eval tasks from their specs (run_eval): the means must be
    the cached ones, and each difference is the mean of per-episode differences with a 95 % half-width."""
    out, _ = smoke
    pc = _paired_compare()
    report = tmp_path / "R.md"
    assert pc.main([str(out), "--report", str(report)]) == 0
    results = json.loads((out / "results.json").read_text())
    paired = json.loads((out / "paired.json").read_text())["environments"]
    for env in ("plain", "obstacle"):
        rows = paired[env]["rows"]
        assert [r["gas"] for r in rows] == ["very_unstable", "neutral"]
        for r in rows:
            cached = {k: results["tasks"][f"eval/{env}/{p}/{r['gas']}"]["result"]["metrics"]["mse"]["mean"]
                      for k, p in (("ours", f"trained:{r['gas']}"), ("all", "trained:all"), ("greedy", "greedy"),
                                   ("random", "random"))}
            assert r["means"] == pytest.approx(cached, rel=1e-9)
            og = r["ours_greedy"]
            assert og["n"] == 32 and og["mean"] == pytest.approx(cached["ours"] - cached["greedy"], rel=1e-9)
            assert r["ours_random3"]["mean"] == pytest.approx(cached["ours"] - cached["random"] / 3, rel=1e-9)
            assert r["all_within"]["mean"] == pytest.approx(cached["all"] - 1.05 * cached["ours"], rel=1e-9)
            assert r["all_within"]["n"] == 32 and r["all_within"]["half"] > 0
            assert og["half"] > 0 and 0 <= og["below"] <= 1
            assert all(c["exact"] for c in r["check"].values())  # same machine, same code: the cached numbers
            assert r["check"]["ours"]["decisions"] == 32 * 77 and "near_ties" not in r["check"]["greedy"]
    text = report.read_text()
    assert "<!-- BEGIN paired-smoke" in text and text.count("| very_unstable |") == 2
    assert text.count("all-types − 1.05 × ours | verdict |") == 2
    assert "all-types within 5 % of the type-specific policy on" in pc.counts_line(paired["plain"]["rows"])
    # the default runs the evaluations in a process pool; in this one process the rows are the same
    assert pc.main([str(out), "--report", str(tmp_path / "R1.md"), "--workers", "1"]) == 0
    again = json.loads((out / "paired.json").read_text())["environments"]
    assert all(again[e]["rows"] == paired[e]["rows"] for e in ("plain", "obstacle"))
    assert "(1 worker)" in (tmp_path / "R1.md").read_text() and "(1 worker)" not in text
    assert text.count("in 8 of 8 evaluations") == 2
    # a cached mean a little off (another CPU's round-off) is reported; one far off is refused
    off = tmp_path / "off"
    off.mkdir()
    mean = results["tasks"]["eval/plain/greedy/neutral"]["result"]["metrics"]["mse"]
    exact = mean["mean"]
    mean["mean"] *= 1.001
    (off / "results.json").write_text(json.dumps(results))
    assert pc.main([str(off), "--report", str(report)]) == 0
    assert "in 7 of 8 evaluations; not in `eval/plain/greedy/neutral`" in report.read_text()
    mean["mean"] = exact * 1.05
    (off / "results.json").write_text(json.dumps(results))
    with pytest.raises(SystemExit, match=r"eval/plain/greedy/neutral: re-run mean MSE .* is not the cached .*> 0.01"):
        pc.main([str(off), "--report", str(report)])
    mean["mean"] = exact
    del results["tasks"]["eval/plain/random/neutral"]
    (off / "results.json").write_text(json.dumps(results))
    with pytest.raises(SystemExit, match="eval/plain/random/neutral: not in the experiment's finished tasks"):
        pc.main([str(off), "--report", str(report)])
    with pytest.raises(SystemExit, match="nowhere/results.json: not found"):
        pc.main([str(tmp_path / "nowhere"), "--report", str(report)])


def test_paired_interval_is_the_normal_one():
    pc = _paired_compare()
    import numpy as np

    d = np.array([-1.0, 0.5, 2.0, -0.5, 1.0, 3.0])
    p = pc.paired(d)
    assert p["mean"] == pytest.approx(statistics.mean(d))
    assert p["half"] == pytest.approx(1.959964 * statistics.stdev(d) / len(d) ** 0.5, rel=1e-6)
    assert p["below"] == pytest.approx(2 / 6)
    assert pc.verdict(p, "A", "B") == "not distinguishable"  # 0.833 ± 1.214
    assert pc.verdict(pc.paired(d + 1.5), "A", "B") == "B" and pc.verdict(pc.paired(d - 2.5), "A", "B") == "A"


def test_bad_experiment_config_exits_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nenvironments = ["moon"]\n')
    p = gdm_experiment(str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "moon" in p.stderr and "Traceback" not in p.stderr
    bad.write_text('nmae = "typo"\n')
    p = gdm_experiment(str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "nmae" in p.stderr


def test_an_empty_experiment_config_is_refused_not_run_as_the_paper_grid(tmp_path):
    """The defaults are the paper's protocol (hours of work): an empty or comment-only file is a mistake."""
    from gdm_edge.errors import ConfigError
    from train.experiment import load_config

    for text in ("", "# nothing yet\n"):
        (tmp_path / "e.toml").write_text(text)
        with pytest.raises(ConfigError, match="at least one field"):
            load_config(str(tmp_path / "e.toml"))
    (tmp_path / "e.toml").write_text('name = "x"\n')
    assert load_config(str(tmp_path / "e.toml")).name == "x"


def _two_eval_tasks(tmp_path):
    cfg = ExperimentConfig(name="t", gases=("neutral",), train_all=False, environments=("plain",), train_config="fast",
                           train_episodes=16, test_episodes=8, baselines=("greedy", "random"), eval_batch=8)
    _, evals = plan(cfg, tmp_path, SMOKE.parent)
    return [s for s in evals if not s["policy"].startswith("trained:")]


@RAY_GROUP
def test_ray_engine_matches_local_engine(tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'gdm-edge[dist]')")
    from train.experiment import run_ray

    specs = _two_eval_tasks(tmp_path)
    assert len(specs) == 2
    local, remote = Cache(tmp_path / "local"), Cache(tmp_path / "ray")
    run_local(specs, 2, local.put)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        run_ray(specs, None, remote.put)
    finally:
        ray.shutdown()
    for s in specs:
        a, b = local.get(s), remote.get(s)
        a.pop("task_wall_s"), b.pop("task_wall_s")
        assert a == b


@pytest.mark.parametrize("shares, blocked", [(True, {"SIGTERM", "SIGHUP"}), (False, {"SIGHUP"}), (None, {"SIGHUP"})])
def test_sigterm_is_blocked_in_ray_s_processes_only_where_they_die_with_the_driver(monkeypatch, shares, blocked):
    """Where Ray has no fate sharing (macOS: no PR_SET_PDEATHSIG), its reaper's SIGTERM to the group is what
    ends the GCS and the raylet after a kill -9 of the driver: blocked, it left them running."""
    pytest.importorskip("ray")
    import ray._private.utils as ray_utils

    from train.experiment import _ray_blocks

    monkeypatch.setattr(ray_utils, "detect_fate_sharing_support", lambda: shares)
    assert {signal.Signals(s).name for s in _ray_blocks()} == blocked


@RAY_GROUP
def test_the_ray_engine_shuts_down_the_ray_it_started_and_puts_back_the_signal_handlers(tmp_path, monkeypatch):
    """ray.init sets its own SIGTERM handler (a sys.exit), which ray.shutdown leaves: run_ray put back only
    SIGTERM, only after a ray.init that succeeded, and left the Ray it started running. Now a run that
    cannot connect, or is interrupted, leaves this process's handlers as they were, and no Ray."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'gdm-edge[dist]')")
    from train.experiment import run_ray

    specs = _two_eval_tasks(tmp_path)
    sigs = [s for s in (signal.SIGTERM, signal.SIGINT, getattr(signal, "SIGHUP", None)) if s is not None]
    found = {s: signal.getsignal(s) for s in sigs}

    def ours(signum, frame):  # a caller's own, as gdm-experiment's and a notebook's
        raise KeyboardInterrupt

    def as_found() -> bool:
        return all(signal.getsignal(s) is h for s, h in before.items())

    def interrupted(spec, result):  # and, where /proc tells, the GCS and the raylet ray.init started have the
        checked = []  # group's SIGTERM and SIGHUP blocked (_ray_blocks: Linux blocks both)
        for d in Path("/proc").glob("[0-9]*"):
            with contextlib.suppress(OSError, ValueError, StopIteration):  # ended meanwhile
                cmd = (d / "cmdline").read_bytes().split(b"\0")[0]
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == os.getpid() and \
                        Path(cmd.decode(errors="replace")).name in ("gcs_server", "raylet"):
                    blk = int(next(ln for ln in (d / "status").read_text().splitlines() if ln.startswith("SigBlk:"))
                              .split()[1], 16)
                    checked.append(d.name)
                    assert all(blk >> (s - 1) & 1 for s in sigs if s != signal.SIGINT), d.name
        assert len(checked) >= 2 or not sys.platform.startswith("linux"), checked
        raise KeyboardInterrupt

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert not ray.is_initialized()
    try:
        for s in sigs:
            if s != signal.SIGINT:
                signal.signal(s, ours)
        before = {s: signal.getsignal(s) for s in sigs}
        with contextlib.suppress(ConfigError):  # no cluster running: ray.init fails, its handler set
            run_ray(specs, "auto", lambda spec, result: None)
        assert as_found() and not ray.is_initialized()
        init = ray.init
        monkeypatch.setattr(ray, "init", lambda **kw: init(num_cpus=2, **kw))  # as the other Ray tests start it
        with pytest.raises(KeyboardInterrupt):
            run_ray(specs, None, interrupted)
        assert as_found() and not ray.is_initialized()
    finally:
        for s, h in found.items():
            signal.signal(s, h)
        ray.shutdown()


def test_task_function_is_deterministic(tmp_path):
    s = _two_eval_tasks(tmp_path)[0]
    a, b = run_task(s), run_task(s)
    a.pop("task_wall_s"), b.pop("task_wall_s")
    assert a == b


def test_cache_counts_only_for_the_task_that_made_it(tmp_path):
    s = _two_eval_tasks(tmp_path)[0]
    cache = Cache(tmp_path / "c")
    cache.put(s, {"metrics": {"x": 1}})
    assert cache.get(s) == {"metrics": {"x": 1}}
    moved = {**s, "model": "/elsewhere/model.pt"} if "model" in s else dict(s)
    assert cache.get(moved) == {"metrics": {"x": 1}}  # location only: still the same task
    assert cache.get({**s, "episodes": s["episodes"] + 1}) is None  # the config changed: run it again
    assert s["code"] == TASK_CODE["eval"]
    assert cache.get({**s, "code": s["code"] + 1}) is None  # made by other code: run it again
    old = {k: v for k, v in s.items() if k != "code"}
    cache.put(old, {"metrics": {"x": 0}})  # a result from before task versions
    assert cache.get(s) is None
    t = {"kind": "train", "env": "plain", "gas": "neutral", "obstacle": False, "preset": "/a/train/configs/paper.toml",
         "episodes": 5000, "seed": 0, "overrides": {"validate_every": 200}, "dir": "/a/out/train/plain/neutral"}
    cache.put(t, {"updates": 7})
    assert cache.get({**t, "preset": "/b/configs/paper.toml", "dir": "/b/out/train/plain/neutral"}) == {"updates": 7}
    assert cache.get({**t, "preset": "/a/train/configs/fast.toml"}) is None
    assert cache.get({**t, "overrides": {}}) is None
    e = {"kind": "eval", "env": "plain", "policy": "trained:neutral", "test_gas": "neutral"}
    assert ":" not in cache.path(e).relative_to(cache.root).as_posix()  # a Windows checkout refuses ':'


def test_no_train_reports_what_is_trained_and_picks_up_a_finished_run(tmp_path):
    one, two = tmp_path / "one.toml", tmp_path / "two.toml"
    body = ('train_all = false\nenvironments = ["plain"]\ntrain_config = "fast"\ntrain_episodes = 16\n'
            'test_episodes = 8\nbaselines = ["greedy"]\neval_batch = 8\n'
            '[train_overrides]\nnum_envs = 16\ncheckpoint_every = 16\nrolling_window = 8\nvalidate_every = 0\n')
    one.write_text('name = "one"\ngases = ["very_unstable"]\n' + body)
    two.write_text('name = "two"\ngases = ["very_unstable", "neutral"]\n' + body)
    out = tmp_path / "out"
    p = gdm_experiment(str(one), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    p = gdm_experiment(str(two), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["tasks_run"] == 2  # the new test column: trained:very_unstable and greedy on neutral
    assert not (out / "train" / "plain" / "neutral").exists()  # nothing trained
    res = json.loads((out / "results.json").read_text())["tasks"]
    assert res["train/plain/neutral"]["result"] is None and res["eval/plain/trained:neutral/neutral"]["result"] is None
    assert res["eval/plain/trained:very_unstable/neutral"]["result"] is not None
    report = (out / "RESULTS.md").read_text()
    assert "neutral: not trained" in report and "| neutral | — (" in report  # the paper's value beside an empty cell
    assert "--no-train`" in report
    # a finished training with no cache entry (as a gdm-train run of the same command leaves it) is picked up
    victim = out / "tasks" / "train" / "plain" / "very_unstable.json"
    before = json.loads(victim.read_text())["result"]
    victim.unlink()
    p = gdm_experiment(str(two), "--out", str(out), "--no-train", "--json")
    # the training re-read, and its two evaluations run again: a training that runs drops its policy's
    # cached evaluations, which nothing ties to the model it leaves
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 3
    after = json.loads(victim.read_text())["result"]
    # re-read, not retrained: the record (counters, its own recorded wall time, the kept snapshot) is the
    # original's; only the training-episode means differ, re-read from metrics.csv's rounded text
    rounded = ("task_wall_s", "mse", "reward", "uncertainty", "unique_cells", "env_steps_per_s")
    assert {k: v for k, v in after.items() if k not in rounded} == {k: v for k, v in before.items() if k not in rounded}
    # "one" after its superset "two" in the same directory would replace two's results with its fewer tasks:
    # refused before any work, one line, nothing written (two after one, above, replaced nothing it lacked)
    kept = {f: (out / f).read_bytes() for f in ("results.json", "RESULTS.md", "invocations.jsonl")}
    p = gdm_experiment(str(one), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "holds experiment 'two', with 5 tasks that 'one' does not have" in p.stderr and str(two) in p.stderr
    assert {f: (out / f).read_bytes() for f in kept} == kept
    p = gdm_experiment(str(two), "--out", str(out), "--no-train", "--json")  # its own rerun: allowed
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0
    (out / "results.json").write_text("{not json")
    p = gdm_experiment(str(two), "--out", str(out), "--no-train")
    assert p.returncode == 2 and "not a gdm-experiment results file" in p.stderr


TINY = ('train_all = false\nenvironments = ["plain"]\ntrain_config = "fast"\ntrain_episodes = 16\n'
        'test_episodes = 8\nbaselines = ["greedy"]\neval_batch = 8\n'
        '[train_overrides]\nnum_envs = 16\ncheckpoint_every = 16\nrolling_window = 8\nvalidate_every = 0\n')


@pytest.mark.slow  # 33-55 s; the default run keeps CI near 15 min
def test_a_changed_training_config_trains_the_policy_again_and_evaluates_the_new_model(tmp_path):
    conf, out = tmp_path / "t.toml", tmp_path / "out"
    conf.write_text('name = "t"\ngases = ["very_unstable"]\n' + TINY)
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    model, ev = out / "train" / "plain" / "very_unstable" / "model.pt", "eval/plain/trained:very_unstable/very_unstable"
    old_model = model.read_bytes()
    old = json.loads((out / "results.json").read_text())["tasks"][ev]["result"]["metrics"]
    conf.write_text('name = "t"\ngases = ["very_unstable"]\n' + TINY + "lr = 0.05\n")  # another training
    # --no-train: the directory's finished training is the old config's, so the policy is not there, and
    # neither is its evaluation (cached for the old model); before the fix both were reported as the new ones
    p = gdm_experiment(str(conf), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0, p.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())["tasks"]
    assert res["train/plain/very_unstable"]["result"] is None and res[ev]["result"] is None
    assert res["eval/plain/greedy/very_unstable"]["result"] is not None
    # a run trains it afresh (a resume of the finished old checkpoint would train nothing) and evaluates it
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 2, p.stderr[-2000:]
    assert "its checkpoint is of another training (lr: 0.001 → 0.05)" in p.stderr
    assert model.read_bytes() != old_model
    got = json.loads((out / "results.json").read_text())["tasks"][ev]
    fresh = run_task(got["task"])["metrics"]
    assert got["result"]["metrics"] == fresh and fresh != old  # the new model's, not the cached old one's
    p = gdm_experiment(str(conf), "--out", str(out), "--json")  # and now it is its own: nothing to do
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0


def _tiny_with_preset(tmp_path, preset: str, extra: str = "", episodes: int = 16):
    conf, out = tmp_path / "t.toml", tmp_path / "out"
    (tmp_path / "my.toml").write_text((ROOT / "train" / "configs" / "fast.toml").read_text() + preset)
    conf.write_text('name = "t"\ngases = ["very_unstable"]\n' + TINY.replace('train_config = "fast"', 'train_config = "my.toml"')
                    .replace("train_episodes = 16", f"train_episodes = {episodes}") + extra)
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    return conf, out, json.loads(p.stdout), p.stderr


@pytest.mark.slow  # 18-30 s: two small grids trained; the default run stays near 15 min
def test_an_edited_preset_file_trains_the_policy_again(tmp_path):
    """The cache key names the preset file; what it holds is checked against the model the
    directory has (before, an edited lr or network reused the old training and its evaluations)."""
    import torch

    _tiny_with_preset(tmp_path, "")
    model = tmp_path / "out" / "train" / "plain" / "very_unstable" / "model.pt"
    edited = (tmp_path / "my.toml").read_text().replace("lr = 0.001", "lr = 0.05", 1)
    assert "lr = 0.05" in edited
    (tmp_path / "my.toml").write_text(edited)
    conf = tmp_path / "t.toml"
    p = gdm_experiment(str(conf), "--out", str(tmp_path / "out"), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 2, p.stderr[-2000:]  # the training, its evaluation
    assert "cached, but its model.pt was trained otherwise than the task trains now (lr: 0.001 → 0.05)" in p.stderr
    assert torch.load(model, weights_only=True)["config"]["train"]["lr"] == 0.05
    p = gdm_experiment(str(conf), "--out", str(tmp_path / "out"), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0


@pytest.mark.parametrize("before, after", [pytest.param(32, 16, marks=pytest.mark.slow),  # ~30 s each: the default
                                           pytest.param(16, 32, marks=pytest.mark.slow)])  # run stays near 15 min
def test_another_episode_count_trains_afresh(tmp_path, before, after):
    """Fewer episodes than the finished checkpoint: before, its resume trained nothing and the 32-episode
    model was cached as the 16-episode task.  More: a resume extends the old run, whose replay β annealed
    over the old total, so it is no fresh run of the new length; the grid trains afresh."""
    import torch

    conf, out, _, _ = _tiny_with_preset(tmp_path, "", episodes=before)
    conf.write_text(conf.read_text().replace(f"train_episodes = {before}", f"train_episodes = {after}"))
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"episodes: {before} → {after}" in p.stderr
    d = out / "train" / "plain" / "very_unstable"
    assert torch.load(d / "model.pt", weights_only=True)["config"]["episodes_done"] == after
    assert len((d / "metrics.csv").read_text().splitlines()) == after + 1
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "my.toml").write_text((tmp_path / "my.toml").read_text())
    _, fout, _, _ = _tiny_with_preset(fresh, "", episodes=after)
    fd = fout / "train" / "plain" / "very_unstable"
    a = torch.load(d / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(fd / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)  # the very training a fresh grid of that length gives


def test_the_baselines_run_in_the_environment_the_trainings_do(tmp_path):
    """[train_overrides.env] budget = 10: greedy is scored on 10-move episodes as the trained policy
    is (before, baselines always ran in the default 77-move environment: 77 cells against 11)."""
    conf, out, _, _ = _tiny_with_preset(tmp_path, "", extra="[train_overrides.env]\nbudget = 10\n")
    tasks = json.loads((out / "results.json").read_text())["tasks"]
    greedy = tasks["eval/plain/greedy/very_unstable"]
    trained = tasks["eval/plain/trained:very_unstable/very_unstable"]
    assert greedy["task"]["env_config"]["budget"] == 10
    assert greedy["result"]["metrics"]["unique_cells"]["mean"] <= 11
    assert trained["result"]["metrics"]["unique_cells"]["mean"] <= 11


def test_a_policy_to_train_loses_its_cached_evaluations_before_it_trains(tmp_path, monkeypatch):
    """Dropped up front: an interrupted training then cannot leave them beside its finished successor."""
    import train.experiment as ex

    cfg = ExperimentConfig(name="t", gases=("neutral", "very_stable"), train_all=False, environments=("plain",),
                           train_config="fast", baselines=("greedy",))
    trains, evals = plan(cfg, tmp_path, SMOKE.parent)
    cache = Cache(tmp_path)
    cache.put(trains[1], {"wall_s": 1.0})  # very_stable trained and cached; neutral to train
    for s in evals:
        cache.put(s, {"metrics": {}})

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ex, "run_local", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ex.execute(trains, evals, cache, "local", 1, None)
    assert sorted(task_id(s) for s in evals if cache.get(s) is None) == [
        "eval/plain/trained:neutral/neutral", "eval/plain/trained:neutral/very_stable"]


def test_a_captured_stderr_gets_the_task_bar_s_final_line_once(tmp_path, monkeypatch, capsys):
    """In a log (``2>log``, a pipe) each task's line was there twice, the last too: tqdm's update and
    set_postfix_str each redrew it, with a carriage return a log keeps; now the start's line, one a minute and
    the final one, once."""
    import re

    import train.experiment as ex

    cfg = ExperimentConfig(name="t", gases=("neutral",), train_all=False, environments=("plain",),
                           train_config="fast", baselines=("greedy", "random", "lawnmower"))
    evals = [s for s in plan(cfg, tmp_path, SMOKE.parent)[1] if not s["policy"].startswith("trained:")]

    def run_local(specs, workers, on_done, on_tick=None):
        for s in specs:
            time.sleep(0.15)  # past tqdm's 0.1 s between redraws
            on_done(s, {"metrics": {}})

    monkeypatch.setattr(ex, "run_local", run_local)
    capsys.readouterr()
    assert ex.execute([], evals, Cache(tmp_path), "local", 1, None) == len(evals) == 3
    lines = [ln for ln in re.split(r"[\r\n]", capsys.readouterr().err) if ln.strip()]
    bars = [ln for ln in lines if "tasks:" in ln]  # the start and (a minute apart: none between) the end, once
    assert len(bars) == 2 and "0/3" in bars[0] and "3/3" in bars[1], lines
    assert task_id(evals[-1]) in lines[-1]  # the last task's name, set after the last update


def test_an_evaluation_counts_only_while_its_model_file_is_the_one_it_evaluated(tmp_path):
    """A model.pt replaced by hand (the grid trained nothing, so it dropped nothing) is evaluated again."""
    conf, out = tmp_path / "t.toml", tmp_path / "out"
    conf.write_text('name = "t"\ngases = ["very_unstable", "neutral"]\n' + TINY)
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())["tasks"]
    ev, model = "eval/plain/trained:very_unstable/very_unstable", out / "train" / "plain" / "very_unstable" / "model.pt"
    other = out / "train" / "plain" / "neutral" / "model.pt"
    assert res[ev]["result"][MODEL_DIGEST] == hashlib.sha256(model.read_bytes()).hexdigest()
    assert model.read_bytes() != other.read_bytes()
    # very_unstable's policy now has neutral's weights; its config stays, so it is still that training's
    # model as far as the config goes (a model trained otherwise is a stale training: tested above)
    import torch

    ckpt = torch.load(model, weights_only=True)
    ckpt["state_dict"] = torch.load(other, weights_only=True)["state_dict"]
    torch.save(ckpt, model)
    p = gdm_experiment(str(conf), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 2, p.stderr[-2000:]  # its two test types
    assert "cached for another version of" in p.stderr
    got = json.loads((out / "results.json").read_text())["tasks"]
    # the oracle: neutral's model on the same test fields, evaluated in the first run under its own name
    assert got[ev]["result"]["metrics"] == res["eval/plain/trained:neutral/very_unstable"]["result"]["metrics"]
    assert got[ev]["result"]["metrics"] != res[ev]["result"]["metrics"]
    # a result cached without the digest (older code) is not taken as the file's either
    f = out / "tasks" / "eval" / "plain" / "trained-neutral" / "neutral.json"
    data = json.loads(f.read_text())
    del data["result"][MODEL_DIGEST]
    f.write_text(json.dumps(data))
    p = gdm_experiment(str(conf), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 1, p.stderr[-2000:]
    p = gdm_experiment(str(conf), "--out", str(out), "--no-train", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0


def test_seed_flag_runs_a_replicate_beside_the_original(tmp_path):
    cfg = tmp_path / "one.toml"
    cfg.write_text('name = "one"\ngases = ["very_unstable"]\ntrain_all = false\nenvironments = ["plain"]\n'
                   'train_config = "fast"\ntrain_episodes = 16\ntest_episodes = 8\nbaselines = ["greedy"]\neval_batch = 8\n'
                   '[train_overrides]\nnum_envs = 16\ncheckpoint_every = 16\nrolling_window = 8\nvalidate_every = 0\n')
    report = tmp_path / "R.md"
    for out, extra in (("s0", ()), ("s3", ("--seed", "3"))):  # --no-train: the baseline is enough here
        p = gdm_experiment(str(cfg), "--out", str(tmp_path / out), "--report", str(report), "--json", "--no-train", *extra)
        assert p.returncode == 0, p.stderr[-2000:]
    r0, r3 = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("s0", "s3"))
    assert r3["config"]["seed"] == 3 and r3["config"]["name"] == "one-seed3" and r0["config"]["name"] == "one"
    assert all(t["task"]["seed"] == 3 for t in r3["tasks"].values())
    g0, g3 = (r["tasks"]["eval/plain/greedy/very_unstable"]["result"]["metrics"] for r in (r0, r3))
    assert g0 != g3  # other test episodes
    text = report.read_text()
    assert "## Experiment `one`" in text and "## Experiment `one-seed3`" in text  # side by side, none replaced
    assert f"--out {tmp_path / 's3'} --seed 3 --no-train`" in text
    p = gdm_experiment(str(cfg), "--out", str(tmp_path / "bad"), "--seed", "-1")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    # --seeds: the config's seed in DIR (cached above: re-rendered), seed 3 in DIR_seed3 (a new directory, the
    # same numbers as --seed 3 gave), then the section across seeds
    p = gdm_experiment(str(cfg), "--out", str(tmp_path / "s0"), "--report", str(report), "--json", "--no-train",
                       "--seeds", "0,3")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["seeds"] == [0, 3]
    r3b = json.loads((tmp_path / "s0_seed3" / "results.json").read_text())
    assert r3b["tasks"]["eval/plain/greedy/very_unstable"]["result"]["metrics"] == g3  # the same replicate as --seed 3
    assert json.loads((tmp_path / "s0" / "results.json").read_text())["seed_flag"] is None
    text = report.read_text()
    assert "## Experiment `one` across seeds 0, 3" in text and text.count("## Experiment `one-seed3`") == 1
    m = [g0["mse"]["mean"], g3["mse"]["mean"]]
    assert f"| greedy | {statistics.mean(m):.3f} ± {statistics.stdev(m):.3f} (2) |" in text
    p = gdm_experiment(str(cfg), "--out", str(tmp_path / "bad"), "--seeds", "1,1")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--seeds" in p.stderr
    for bad in ("0,x", "2", "0,-1", ""):
        with pytest.raises(ConfigError):
            parse_seeds(bad)
    assert parse_seeds("2, 0,1") == [2, 0, 1]
    with pytest.raises(ConfigError):
        experiment_main([str(cfg), "--out", str(tmp_path / "bad"), "--seed", "1", "--seeds", "0,1"])
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow  # 33-55 s; the default run keeps CI near 15 min
def test_keep_best_keeps_each_policys_seed_lowest_on_common_validation_and_tests_it_on_the_first_seeds_fields(tmp_path):
    """--seeds 0,1 --keep-best: each policy's validation MSE is an independent evaluation of that seed's
    model on (VALID_STREAM, validation_seed, k); the kept seed is the lower; a policy kept from seed 0
    has seed 0's test numbers, one kept from seed 1 its model's on seed 0's test fields; baselines seed 0's."""
    from train.train_config import VALID_STREAM
    from train.evaluate import evaluate
    from train.experiment import run_eval
    from train.qpolicy import TorchQPolicy

    gases = ["very_unstable", "neutral"]
    cfg = tmp_path / "one.toml"
    cfg.write_text('name = "one"\ngases = ["very_unstable", "neutral"]\ntrain_all = true\nenvironments = ["plain"]\n'
                   'train_config = "fast"\ntrain_episodes = 16\ntest_episodes = 8\nbaselines = ["random", "greedy"]\n'
                   'eval_batch = 8\nvalidation_episodes = 16\n[train_overrides]\nnum_envs = 16\ncheckpoint_every = 16\n'
                   'rolling_window = 8\nvalidate_every = 0\n')
    report = tmp_path / "R.md"
    args = (str(cfg), "--out", str(tmp_path / "s0"), "--report", str(report), "--json", "--seeds", "0,1", "--keep-best")
    p = gdm_experiment(*args)
    assert p.returncode == 0, p.stderr[-2000:]
    res = {s: json.loads((tmp_path / d / "results.json").read_text()) for s, d in ((0, "s0"), (1, "s0_seed1"))}
    best = json.loads((tmp_path / "s0_best" / "results.json").read_text())
    assert best["config"]["name"] == "one-best" and best["config"]["seed"] == 0
    kept = best["best_of"]["kept"]
    assert sorted(kept) == ["plain/all", "plain/neutral", "plain/very_unstable"]
    for key, per_seed in best["best_of"]["validation_mse"].items():
        gas = key.split("/")[1]
        for s, d in ((0, "s0"), (1, "s0_seed1")):
            pol = TorchQPolicy.load(tmp_path / d / "train" / "plain" / gas / "model.pt")
            v = evaluate(pol, pol.env_config(), tuple(gases) if gas == "all" else gas, 16, seed=(VALID_STREAM, 99),
                         batch_size=8, progress=False).summary()["mse"]["mean"]
            assert per_seed[str(s)] == pytest.approx(v, abs=1e-12)
        assert kept[key] == (1 if per_seed["1"] < per_seed["0"] else 0)
        for te in gases:
            tid = f"eval/plain/trained:{gas}/{te}"
            got = best["tasks"][tid]["result"]["metrics"]
            if kept[key] == 0:
                assert got == res[0]["tasks"][tid]["result"]["metrics"]
            else:
                spec = {"policy": f"trained:{gas}", "model": str(tmp_path / "s0_seed1" / "train" / "plain" / gas / "model.pt"),
                        "obstacle": False, "test_gas": te, "episodes": 8, "seed": 0, "batch": 8}
                assert got["mse"]["mean"] == pytest.approx(run_eval(spec).summary()["mse"]["mean"], abs=1e-12)
                assert got != res[1]["tasks"][tid]["result"]["metrics"]  # seed 1's own test fields differ
        assert best["tasks"][f"train/{key}"] == res[kept[key]]["tasks"][f"train/{key}"]
    # both branches, whichever seeds this machine's trainings keep: all-types from seed 1, neutral from seed 0
    from train.experiment import best_plan, load_config

    dirs = {0: tmp_path / "s0", 1: tmp_path / "s0_seed1"}
    taken, todo = best_plan(load_config(str(cfg)), [(0, res[0]), (1, res[1])],
                            {("plain", "all"): 1, ("plain", "neutral"): 0}, dirs, tmp_path)
    assert sorted(task_id(t) for t in todo) == [f"eval/plain/trained:all/{te}" for te in ("neutral", "very_unstable")]
    assert all(t["train_seed"] == 1 and t["seed"] == 0 and t["model"] == str(dirs[1] / "train/plain/all/model.pt")
               for t in todo)
    assert taken["eval/plain/trained:neutral/very_unstable"] == res[0]["tasks"]["eval/plain/trained:neutral/very_unstable"]
    assert taken["train/plain/all"] == res[1]["tasks"]["train/plain/all"]
    assert not any(k.startswith("eval/plain/trained:very_unstable/") or k == "train/plain/very_unstable" for k in taken)
    assert "eval/plain/greedy/neutral" in taken
    for b in ("random", "greedy"):
        for te in gases:
            tid = f"eval/plain/{b}/{te}"
            assert best["tasks"][tid] == res[0]["tasks"][tid]
    text = report.read_text()
    assert "## Experiment `one-best`" in text and "| no obstacle | all | " in text
    assert f"Command: `gdm-experiment {cfg} --out {tmp_path / 's0'} --seeds 0,1 --keep-best`" in text
    p = gdm_experiment(*args, "--status")  # says what DIR_best has, writes nothing
    st = json.loads(p.stdout)["best"]
    assert p.returncode == 0 and st["validations_done"] == "6/6" and st["running"] == "no"
    assert st["kept_seeds"] == ", ".join(f"{k} {v}" for k, v in kept.items())
    p = gdm_experiment(*args)  # all cached: re-rendered, nothing run
    assert p.returncode == 0 and json.loads(p.stdout)["best"]["tasks_run"] == 0
    for bad in (("--seed", "1", "--keep-best"), ("--seeds", "0,99", "--keep-best")):
        p = gdm_experiment(str(cfg), "--out", str(tmp_path / "bad"), *bad)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad_best").exists()
    other = json.loads((tmp_path / "s0_best" / "results.json").read_text())
    other["config"]["name"] = "another-best"
    (tmp_path / "s0_best" / "results.json").write_text(json.dumps(other))
    p = gdm_experiment(*args)  # DIR_best holds another experiment's grid: refused before any work
    assert p.returncode == 2 and "another-best" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_choose_best_takes_the_lowest_validation_mse_and_the_earlier_seed_on_a_tie():
    from train.experiment import choose_best

    v = lambda env, gas, s: {"env": env, "gas": gas, "train_seed": s}  # noqa: E731
    scores = [(v("plain", "neutral", 3), 0.5), (v("plain", "neutral", 1), 0.4), (v("plain", "all", 1), 0.7),
              (v("plain", "all", 3), 0.7), (v("obstacle", "all", 3), 0.2), (v("obstacle", "all", 1), 0.3)]
    assert choose_best(scores, [3, 1]) == {("plain", "neutral"): 1, ("plain", "all"): 3, ("obstacle", "all"): 3}
    assert choose_best(scores, [1, 3])[("plain", "all")] == 1


def _results(seed: int, mse: dict, gases=("very_unstable", "neutral")) -> dict:
    """A results.json of a grid with the given per-cell mean MSEs ``{(policy, test): value}``."""
    cfg = {"name": "syn", "gases": list(gases), "train_all": True, "environments": ["plain"], "test_episodes": 10,
           "baselines": ["random", "greedy"], "seed": seed}
    tasks = {f"eval/plain/{pol}/{te}": {"result": {"metrics": {"mse": {"mean": v, "std": 0.0},
                                                               "reward": {"mean": -v, "std": 0.0}}}}
             for (pol, te), v in mse.items()}
    return {"config": cfg, "tasks": tasks}


def test_seed_report_pairs_each_comparison_over_the_seeds_both_sides_have(tmp_path):
    from train.experiment_report import write_seed_report

    vu, ne = "very_unstable", "neutral"
    base = {("random", vu): 0.6, ("random", ne): 2.4}
    reps = [
        # seed 0 has everything; ours 0.9 on neutral against greedy 0.95
        (0, _results(0, {**base, ("greedy", vu): 0.30, ("greedy", ne): 0.95, (f"trained:{vu}", vu): 0.31,
                         (f"trained:{ne}", ne): 0.90, ("trained:all", vu): 0.20, ("trained:all", ne): 0.93})),
        # seeds 1, 2: no type-specific policies, greedy much better on neutral there
        (1, _results(1, {**base, ("greedy", vu): 0.29, ("greedy", ne): 0.50, ("trained:all", vu): 0.25,
                         ("trained:all", ne): 0.60})),
        (2, _results(2, {**base, ("greedy", vu): 0.28, ("greedy", ne): 0.50, ("trained:all", vu): 0.24,
                         ("trained:all", ne): 0.40})),
    ]
    report = tmp_path / "R.md"
    s = write_seed_report(reps, report, "gdm-experiment x.toml --out d --seeds 0,1,2", tmp_path / "d")["plain"]
    # paired over seed 0 alone, ours (0.90) is below greedy (0.95) on neutral, not on very_unstable (0.31 > 0.30);
    # against greedy's mean over all three seeds (0.65) it would not be
    assert s["mse_le_greedy"] == "1/2"
    assert s["mse_le_random_third"] == "0/2"  # 0.31 > 0.6/3, 0.90 > 2.4/3
    # all-types over three seeds: very_unstable 0.23 vs 0.29 (yes); neutral 0.643 vs 0.65 (yes)
    assert s["all_le_greedy"] == "2/2"
    # within 5 % of the type-specific, over seed 0 only: 0.20 <= 1.05 * 0.31 yes; 0.93 <= 0.945 yes
    assert s["all_within_5pct"] == "2/2"
    text = report.read_text()
    all_ne = [0.93, 0.60, 0.40]
    assert f"| all | 0.230 ± {statistics.stdev([0.20, 0.25, 0.24]):.3f} (3) | {statistics.mean(all_ne):.3f} ± " \
           f"{statistics.stdev(all_ne):.3f} (3) |" in text
    assert f"| {vu} | 0.310 (1) | — |" in text
    assert "seed 0: type-specific 1/2, all-types 2/2; seed 1: type-specific not trained, all-types 1/2" in text
    assert "![final MSE across seeds](d/figures/seeds_plain.png)" in text and (tmp_path / "d/figures/seeds_plain.png").is_file()


def test_schedule_starts_baselines_at_once_and_each_policys_evaluations_after_its_training(tmp_path):
    cfg = ExperimentConfig(name="t", gases=("very_unstable", "neutral"), train_all=True, environments=("plain", "obstacle"),
                           train_config="fast", baselines=("greedy", "limit"))
    trains, evals = plan(cfg, tmp_path, SMOKE.parent)
    assert task_id(trains[0]) == "train/plain/very_unstable"
    todo = trains[1:]  # as if trains[0] were cached: it is not run again
    sched = Schedule(todo, evals)
    order = [task_id(s) for s in sched.first]
    first = set(order)
    assert {task_id(s) for s in todo} <= first
    # the cached training's evaluations first, then the baselines (every comparison needs them, and a
    # partial report of an hours-long run has them), then the trainings
    kinds = ["ready" if "trained:" in t else "train" if t.startswith("train/") else "baseline" for t in order]
    assert kinds == sorted(kinds, key=["ready", "baseline", "train"].index), kinds
    assert set(kinds) == {"ready", "baseline", "train"}
    assert all(task_id(s) in first for s in evals if not s["policy"].startswith("trained:"))  # 2 envs x 2 tests x 2
    # the cached training's evaluations are ready now; no other trained policy's is
    ready = {task_id(s) for s in evals if s["policy"].startswith("trained:")} & first
    assert ready == {f"eval/plain/trained:very_unstable/{g}" for g in ("very_unstable", "neutral")}
    released = []
    for t in todo:
        got = sched.done(t)
        assert {s["policy"] for s in got} == {f"trained:{t['gas']}"} and {s["env"] for s in got} == {t["env"]}
        released += got
        assert sched.done(t) == []  # released once
    assert len(released) + len(first) == len(todo) + len(evals)
    assert sched.done(evals[0]) == []  # an evaluation releases nothing


def test_local_engine_runs_what_a_finished_task_releases(tmp_path):
    a, b = _two_eval_tasks(tmp_path)
    seen = []

    def on_done(spec, result):
        seen.append(spec["policy"])
        return [b] if spec is a else []

    run_local([a], 2, on_done, on_tick=lambda: None, tick_s=0.01)  # progress ticks do not disturb the run
    assert seen == [a["policy"], b["policy"]]


def test_local_engine_runs_released_tasks_before_the_waiting_ones(tmp_path):
    """A finished training's evaluations (short) run before the trainings still waiting (hours each),
    so a long run's results arrive, and are cached, as it goes."""
    a, b = _two_eval_tasks(tmp_path)
    c = {**b, "seed": b["seed"] + 1}
    seen = []

    def on_done(spec, result):
        seen.append((spec["policy"], spec["seed"]))
        return [b] if spec is a else []

    run_local([a, c], 1, on_done)
    assert seen == [(a["policy"], a["seed"]), (b["policy"], b["seed"]), (c["policy"], c["seed"])]


def test_all_types_overrides_change_the_all_types_training_only(tmp_path):
    """all_types_overrides reach the all-types policy's gdm-train and nothing else: every type-specific
    training (and so its cached task) is the same task as without them."""
    kw = dict(name="t", gases=("very_unstable", "neutral"), train_all=True, environments=("plain", "obstacle"),
              train_config="fast", train_episodes=300, train_overrides={"validate_every": 100})
    plain, _ = plan(ExperimentConfig(**kw), tmp_path, SMOKE.parent)
    both, _ = plan(ExperimentConfig(**kw, all_types_overrides={"gas_reward_norm": "greedy", "validate_every": 50}),
                   tmp_path, SMOKE.parent)
    assert [s["gas"] for s in both] == ["very_unstable", "neutral", "all"] * 2
    for a, b in zip(plain, both):
        if b["gas"] == "all":
            assert b["overrides"] == {"validate_every": 50, "gas_reward_norm": "greedy"}
            assert task_key(a) != task_key(b)
        else:
            assert b["overrides"] == {"validate_every": 100} and task_key(a) == task_key(b)



def test_all_types_overrides_may_not_change_the_environment(tmp_path):
    """The all-types policy's cells sit beside the type-specific ones and the baselines, which run in
    the type-specific trainings' environment: an [all_types_overrides.env] that changes it is refused
    (exit 2, one line), and one that restates it is accepted."""
    kw = dict(name="t", gases=("very_unstable", "neutral"), train_all=True, environments=("plain",),
              train_config="fast", train_episodes=300)
    with pytest.raises(ConfigError, match="all_types_overrides.env"):
        plan(ExperimentConfig(**kw, all_types_overrides={"env": {"budget": 50}}), tmp_path, SMOKE.parent)
    trains, _ = plan(ExperimentConfig(**kw, all_types_overrides={"env": {"budget": 77}}), tmp_path, SMOKE.parent)
    assert [t["gas"] for t in trains] == ["very_unstable", "neutral", "all"]
    # the same world set for every training is fine: the baselines run in it too
    _, evals = plan(ExperimentConfig(**kw, train_overrides={"env": {"budget": 50}},
                                     all_types_overrides={"env": {"budget": 50}}), tmp_path, SMOKE.parent)
    assert all(e["env_config"]["budget"] == 50 for e in evals if not e["policy"].startswith("trained:"))
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\ngases = ["neutral"]\nenvironments = ["plain"]\ntrain_config = "fast"\n'
                   '[all_types_overrides.env]\nbudget = 40\n')
    p = gdm_experiment(str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "all_types_overrides.env" in p.stderr and not (tmp_path / "o" / "results.json").exists()

def test_progress_shows_the_episodes_each_running_training_has_logged(tmp_path):
    cfg = ExperimentConfig(name="t", gases=("very_unstable", "neutral"), train_all=True, environments=("plain",),
                           train_config="fast", train_episodes=300)
    trains, _ = plan(cfg, tmp_path, SMOKE.parent)
    assert trainings_progress(trains) == ""  # none started
    for spec, episodes in zip(trains, (120, 0)):
        d = Path(spec["dir"])
        d.mkdir(parents=True)
        (d / "metrics.csv").write_text("episode,reward\n" + "".join(f"{k},1.0\n" for k in range(episodes)))
    assert trainings_progress(trains) == "plain/very_unstable 120/300 ep"
    # with metrics.csv's wall time: the time left at the last 100 episodes' pace (2 s each here)
    m = Path(trains[0]["dir"]) / "metrics.csv"
    m.write_text("episode,reward,wall_s\n" + "".join(f"{k},1.0,{50.0 + (k if k < 19 else 2 * k - 18)}\n" for k in range(120)))
    now = m.stat().st_mtime
    assert trainings_progress(trains, now=now) == "plain/very_unstable 120/300 ep ~6 min left"  # 180 × 2 s
    m.write_text("episode,reward,wall_s\n" + "".join(f"{k},1.0,{10.0 * k}\n" for k in range(120)))
    assert trainings_progress(trains, now=m.stat().st_mtime) == "plain/very_unstable 120/300 ep ~30 min left"
    assert trainings_progress(trains, now=m.stat().st_mtime + 400) == "plain/very_unstable 120/300 ep (waiting)"
    big = {**trains[0], "episodes": 1000}
    assert trainings_progress([big], now=m.stat().st_mtime) == "plain/very_unstable 120/1000 ep ~2 h 26 min left"


def test_time_left_schedules_the_waiting_trainings_on_the_first_free_worker(tmp_path):
    cfg = ExperimentConfig(name="t", gases=("very_unstable", "neutral"), train_all=True, environments=("plain",),
                           train_config="fast", train_episodes=300)
    trains, _ = plan(cfg, tmp_path, SMOKE.parent)  # very_unstable, neutral, all
    assert trainings_time_left(trains, 2) is None  # nothing is training: no pace to go by
    for spec, episodes in zip(trains, (120, 0, 60)):
        d = Path(spec["dir"])
        d.mkdir(parents=True)
        (d / "metrics.csv").write_text("episode,reward,wall_s\n" + "".join(f"{k},1.0,{2.0 * k}\n" for k in range(episodes)))
    running = Path(trains[0]["dir"]) / "metrics.csv"
    now = running.stat().st_mtime
    waiting = Path(trains[2]["dir"]) / "metrics.csv"
    os.utime(waiting, (now - 600, now - 600))  # stopped 10 min ago: waiting for a worker
    # the running one: 180 episodes × 2 s; then neutral (300 × 2 s) on the idle worker at 0 and the
    # waiting one (240 × 2 s) on the first worker free, the running one's at 360 s
    # (a core per worker: each training at its measured 2 s per episode)
    assert trainings_time_left(trains, 2, now=now, cores=2) == (840.0, 2.0)
    assert trainings_time_left(trains, 1, now=now, cores=2) == (360.0 + 600 + 480, 2.0)
    assert trainings_time_left(trains, 4, now=now, cores=4) == (600.0, 2.0)
    # more workers than cores share them: 3 on 2 cores run at 1/3 episode/s until the running one's 180
    # are done (540 s), then two at 1/2 (the waiting one's 60 left: 120 s), then neutral's last 60 alone
    assert trainings_time_left(trains, 3, now=now, cores=2) == pytest.approx((780.0, 2.0))
    # on one core it is all the work, 720 episodes × 2 s, however many workers
    assert trainings_time_left(trains, 4, now=now, cores=1) == pytest.approx((1440.0, 2.0))
    assert trainings_time_left(trains, 2, now=now + 400) is None  # none wrote in the last 5 minutes
    # two running at 2 and 4 s per episode on one core: 0.75 episode/s in all, 4/3 s per episode alone
    mid = Path(trains[1]["dir"]) / "metrics.csv"
    mid.write_text("episode,reward,wall_s\n" + "".join(f"{k},1.0,{4.0 * k}\n" for k in range(100)))
    os.utime(mid, (now, now))
    got = trainings_time_left(trains, 2, now=now, cores=1)
    assert got == pytest.approx(((180 + 200 + 240) * 4 / 3, 4 / 3))


def test_a_failed_task_cancels_the_queued_ones(tmp_path):
    """A failing task ends the run at once: the tasks still queued never start (before, every queued
    training ran to its end before the error showed)."""
    cfg = ExperimentConfig(name="t", gases=GAS_NAMES, train_all=False,
                           environments=("plain",), train_config="fast", train_episodes=16, test_episodes=8,
                           baselines=("greedy",), eval_batch=8,
                           train_overrides={"num_envs": 16, "checkpoint_every": 16, "rolling_window": 8, "validate_every": 0})
    trains, evals = plan(cfg, tmp_path, SMOKE.parent)
    bad = {**evals[-1], "policy": "no-such-policy"}
    done = []
    with pytest.raises(KeyError):
        run_local([bad, *trains], 1, lambda s, r: done.append(s))
    started = [s for s in trains if Path(s["dir"]).exists()]
    # the pool held the failing task alone: no training started (the pool's call queue used to start
    # workers + 1 of them after the failure)
    assert len(trains) == 6 and not started and not done


def test_no_train_keeps_a_policy_trained_in_one_environment_but_not_the_other(tmp_path):
    cfg = ExperimentConfig(name="t", gases=("neutral",), train_all=False, environments=("plain", "obstacle"),
                           train_config="fast", baselines=("greedy",))
    trains, evals = plan(cfg, tmp_path, SMOKE.parent)
    cache = Cache(tmp_path)
    cache.put(trains[0], {"wall_s": 1.0})  # plain/neutral trained; obstacle/neutral not
    got_t, got_e = trained_only(trains, evals, cache)
    assert [task_id(s) for s in got_t] == ["train/plain/neutral"]
    # before the fix the policy name alone was looked up, so plain's evaluation was dropped too
    assert sorted(task_id(s) for s in got_e) == ["eval/obstacle/greedy/neutral", "eval/plain/greedy/neutral",
                                                 "eval/plain/trained:neutral/neutral"]


def _start_long(tmp_path, *flags, gases='["neutral"]', baselines="[]", preexec_fn=None, num_envs=4):
    """gdm-experiment on a 100000-episode fast.toml training (``num_envs`` environments a batch), in its own
    process group (so a test's finally leaves no orphan); (process, out, its metrics.csv) once two batches
    are logged, or once the command ended."""
    cfg = tmp_path / "long.toml"
    cfg.write_text(f'name = "long"\ngases = {gases}\ntrain_all = false\nenvironments = ["plain"]\n'
                   f'train_config = "fast"\ntrain_episodes = 100000\ntest_episodes = 8\nbaselines = {baselines}\n'
                   f'eval_batch = 8\n[train_overrides]\nnum_envs = {num_envs}\ncheckpoint_every = 100000\n'
                   'validate_every = 0\n')
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-c", "from train.experiment import cli; cli()", str(cfg), "--out", str(out),
                          "--json", *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=preexec_fn)
    metrics = out / "train" / "plain" / "neutral" / "metrics.csv"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and p.poll() is None:
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 2 * num_envs + 1:  # two batches logged
            break
        time.sleep(0.2)
    return p, out, metrics


def _in_session(sid: int) -> list[int]:
    """The processes of session ``sid`` (where /proc lists them): a Ray worker runs in a process group of its own."""
    pids = []
    for d in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError):  # ended meanwhile
            if os.getsid(int(d.name)) == sid:
                pids.append(int(d.name))
    return pids


def _wait_until_the_group_ends(p, what: str, within_s: float = 60.0) -> None:
    """Wait for the last process of ``p``'s process group and session (its workers; ``p`` started a session
    of its own) to end; fail, naming ``what``, if one is still there after ``within_s`` (a hang guard)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            if not _in_session(p.pid):
                return
        time.sleep(0.2)
    pytest.fail(f"{what} still running after {within_s:.0f} s")


@pytest.mark.parametrize("engine,sigint,sig,group", [
    ("local", "default", signal.SIGTERM, False), ("local", "ignored", signal.SIGTERM, False),
    pytest.param("ray", "default", signal.SIGTERM, False, marks=RAY_GROUP),
    ("local", "default", signal.SIGHUP, True),  # the terminal gone: every process of the group gets it
    pytest.param("ray", "default", signal.SIGHUP, True, marks=RAY_GROUP),
    pytest.param("ray", "default", signal.SIGTERM, True, marks=[RAY_GROUP, pytest.mark.slow])])  # passed before: a stop of 1 s
def test_sigterm_to_the_command_alone_checkpoints_the_running_training(tmp_path, engine, sigint, sig, group):
    """`kill PID` (or `timeout`, systemd) reaches gdm-experiment, not its workers: it passes one Ctrl-C
    on, so the training finishes its batch and checkpoints, and the command exits 130, its workers gone and
    DIR free. The same when the command was started with SIGINT ignored (`cmd &` in a script), which it
    warns about, and with the Ray engine (its local instance), whose cancelled training is waited for before
    Ray shuts down; for the Ray engine also a SIGHUP or SIGTERM to the group, which reached the GCS and the
    raylet (in the driver's group): the SIGHUP killed them, and the driver, cancelling, was ended by Ray
    60 s on, exit 1, the training not stopped (the SIGTERM did the same to a stop longer than that)."""
    from train.runlock import holder

    if engine == "ray":
        pytest.importorskip("ray", reason="ray is not installed (pip install 'gdm-edge[dist]')")
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint == "ignored" else None
    p, out, metrics = _start_long(tmp_path, "--workers", "1", "--engine", engine, preexec_fn=ignore)
    try:
        if group:
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
        _, stderr = p.communicate(timeout=120)  # a hang guard
        _wait_until_the_group_ends(p, "the workers of the stopped command")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert (f"`kill {p.pid}` (SIGTERM)" in stderr) == (sigint == "ignored"), stderr[-2000:]
    _assert_stopped_once_at_a_batch_end(p, out, metrics, stderr, engine, num_envs=4)
    assert stderr.rstrip().endswith("gdm-experiment: interrupted") and holder(out) is None, stderr[-2000:]


def _assert_stopped_once_at_a_batch_end(p, out, metrics, stderr: str, engine: str, num_envs: int) -> None:
    """The command of ``_start_long`` exited 130, its training checkpointed at a batch's end: the first
    stop's clean end, not an abort in the middle of one (a second signal: a worker that took the group's
    signal besides the driver's Ctrl-C got one), so no partial episode's steps; the invocation recorded."""
    assert p.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr
    ckpt = out / "train" / "plain" / "neutral" / "checkpoint.pt"
    assert ckpt.is_file()  # only the stop writes one (checkpoint_every is past the end)
    rows = len(metrics.read_text().splitlines()) - 1
    assert rows >= 2 * num_envs and rows % num_envs == 0
    import torch

    counters = torch.load(ckpt, weights_only=True)["state"]["counters"]
    assert counters["episodes_done"] == rows and counters["env_steps"] == rows * 77
    (rec,) = [json.loads(ln) for ln in (out / "invocations.jsonl").read_text().splitlines()]
    assert rec["outcome"] == "interrupted" and rec["tasks_done"] == 0 and rec["engine"] == engine


# 15 s each (real trainings): the group SIGTERM's count is also held by the fake-training case of
# test_each_training_takes_as_many_stops_as_the_command_got_whatever_their_timing in the default run
@pytest.mark.parametrize("sig,group", [(signal.SIGINT, False), pytest.param(signal.SIGTERM, True, marks=pytest.mark.slow)],
                         ids=["kill -INT PID", "kill -TERM -PGID"])
def test_a_ctrl_c_to_the_command_alone_or_a_sigterm_to_its_group_stops_the_training_once(tmp_path, sig, group):
    """`kill -INT PID` (an IDE's stop button) reaches gdm-experiment alone, but it was taken for the terminal's
    Ctrl-C, which reaches the workers too: nothing was passed on, and the training ran on for STOP_WAIT_S
    (600 s). `kill -TERM -PGID` (docker stop with an init, systemd's KillMode=control-group) reached the
    training itself, and the driver passed a Ctrl-C more on: two signals, the batch in flight aborted. Now
    the workers count the stops they take, and the driver passes one on to those that took none: each
    training takes one stop, finishes its batch and checkpoints. (A batch of 32 episodes takes seconds,
    so a second signal lands inside it.)"""
    p, out, metrics = _start_long(tmp_path, "--workers", "1", num_envs=32)
    try:
        assert p.poll() is None, p.stderr.read()[-2000:]
        if group:
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
        _, stderr = p.communicate(timeout=120)  # a hang guard: before, the lone Ctrl-C waited for 600 s
        _wait_until_the_group_ends(p, "the worker of the stopped command")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    _assert_stopped_once_at_a_batch_end(p, out, metrics, stderr, "local", num_envs=32)
    assert stderr.count("stopping after the 32 episode(s) in flight") == 1, stderr[-2000:]


def test_a_second_ctrl_c_while_the_training_checkpoints_ends_the_command_with_the_directory_free(tmp_path):
    """Ctrl-C, and again while the stopped training finished its batch: the second KeyboardInterrupt
    landed in the pool's shutdown, in its join of the pool's manager thread, which Python then took for
    ended; the command went to its exit before that thread had told the worker to stop, and waited there
    for ever on the worker, idle on the pool's queue and holding DIR/run.lock (a training that exited 130
    racing the driver's own Ctrl-C did the same with one Ctrl-C). Now the signals are counted while the
    pool winds down: the training checkpoints (the second Ctrl-C, which reached the driver alone, is passed
    on: it stops at once), the worker exits, and so does the command, 130."""
    from train.runlock import holder

    p, out, metrics = _start_long(tmp_path, "--workers", "1", num_envs=32)  # a batch: seconds
    try:
        assert p.poll() is None, p.stderr.read()[-2000:]
        os.killpg(p.pid, signal.SIGINT)  # Ctrl-C at the terminal: the command and its worker
        seen = []
        for line in p.stderr:  # the worker took it: it finishes its batch (seconds), the driver waits for it
            seen.append(line)
            if "stopping after the 32 episode(s) in flight" in line:
                break
        p.send_signal(signal.SIGINT)  # Ctrl-C again, at the command alone: passed on, the training stops at once
        _, stderr = p.communicate(timeout=120)
        stderr = "".join(seen) + stderr
        _wait_until_the_group_ends(p, "the worker of the interrupted command")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, stderr[-2000:]
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr[-2000:]
    import torch

    counters = torch.load(out / "train" / "plain" / "neutral" / "checkpoint.pt", weights_only=True)["state"]["counters"]
    rows = len(metrics.read_text().splitlines()) - 1
    assert counters["episodes_done"] == rows and rows % 32 == 0 and rows >= 64
    assert holder(out) is None and holder(out / "train" / "plain" / "neutral") is None


def test_a_training_a_ctrl_c_stopped_is_an_interrupted_task_not_a_failed_one(tmp_path, monkeypatch):
    """gdm-train's exit 130 (stopped by a Ctrl-C or SIGTERM, checkpointed) was a RuntimeError in the worker:
    a driver that saw it before its own Ctrl-C took the run for a failed one and passed a Ctrl-C more on to
    the other workers, whose trainings then dropped their batch in flight. Now the task is interrupted."""
    import train.train_cli as tc

    cfg = ExperimentConfig(name="t", gases=("neutral",), train_all=False, environments=("plain",), train_config="fast",
                           train_episodes=16, test_episodes=8, baselines=(), eval_batch=8)
    (train,), _ = plan(cfg, tmp_path, SMOKE.parent)
    monkeypatch.setattr(tc, "main", lambda argv, on_stop=None: 130)
    with pytest.raises(KeyboardInterrupt, match="train/plain/neutral: gdm-train was interrupted"):
        run_task(train)


STUCK_TASK = """
import os, signal, sys, threading, time
from pathlib import Path
import train.experiment as ex

started = Path(sys.argv[1])

def stuck(spec):  # a task deaf to Ctrl-C that never ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    started.touch()
    while True:
        time.sleep(1)

def ctrl_c():
    while not started.exists():
        time.sleep(0.05)
    os.kill(os.getpid(), signal.SIGINT)

ex.run_task = stuck  # the forked worker runs it
ex.STOP_WAIT_S = ex.ABORT_WAIT_S = 1.0
threading.Thread(target=ctrl_c, daemon=True).start()
try:
    ex.run_local([{"kind": "eval"}], 1, lambda spec, result: None)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""


def test_a_task_that_does_not_stop_is_killed_and_the_run_ends_interrupted(tmp_path):
    """The pool's shutdown after a Ctrl-C waited for the running tasks however long they took: one that
    did not stop kept the command (and DIR/run.lock) for ever. Now a task that has not ended within
    STOP_WAIT_S is told to stop at once, and one still there ABORT_WAIT_S later is killed."""
    p = subprocess.Popen([sys.executable, "-c", STUCK_TASK, str(tmp_path / "started")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=ROOT)
    try:
        out, err = p.communicate(timeout=120)
        _wait_until_the_group_ends(p, "the stuck worker")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130 and out.strip() == "interrupted", err[-2000:]
    assert "Traceback" not in err and "Exception ignored" not in err, err[-2000:]


ONE_STOPPED_ALONE = """
import signal, sys, time
from pathlib import Path
import train.experiment as ex

told = Path(sys.argv[1])

def task(spec):
    if spec["kind"] == "stopped":  # a training whose worker alone was signalled (kill -INT PID): it ends in 130
        time.sleep(0.5)  # the other task is running by now
        raise KeyboardInterrupt("train/plain/neutral: gdm-train was interrupted")
    try:  # a training that runs until it is told to stop
        while True:
            time.sleep(0.05)
    except KeyboardInterrupt:
        told.write_text("told to stop")
        return {}

ex.run_task = task  # the forked workers run it
ex.STOP_WAIT_S = ex.ABORT_WAIT_S = 1e6  # only a Ctrl-C passed on ends the other task
try:
    ex.run_local([{"kind": "stopped"}, {"kind": "long"}], 2, lambda spec, result: None)
except KeyboardInterrupt as e:
    print("interrupted:", e, flush=True)
    sys.exit(130)
"""


def test_a_task_stopped_alone_stops_the_others(tmp_path):
    """A training that ended in 130 with no signal to the driver (its worker signalled alone) left the others
    running for STOP_WAIT_S (600 s), then gave them 60 s: no Ctrl-C had reached them. Now it is passed on."""
    told = tmp_path / "told"
    p = subprocess.Popen([sys.executable, "-c", ONE_STOPPED_ALONE, str(told)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=ROOT)
    try:
        out, err = p.communicate(timeout=120)  # a hang guard: before, it waited for the 1e6 s
        _wait_until_the_group_ends(p, "the workers")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130 and out.strip() == "interrupted: train/plain/neutral: gdm-train was interrupted", \
        (out, err[-2000:])
    assert told.read_text() == "told to stop"


COUNTS_ITS_STOPS = """
import signal, sys, time
from pathlib import Path
import train.experiment as ex

started, ended = Path(sys.argv[1]), Path(sys.argv[2])

def training(spec):  # as gdm-train takes its stops: the first ends the batch in flight, a second aborts it
    took = []

    def on_stop(signum, frame):
        ex._took_a_stop(signum)  # as gdm-train's on_stop counts them
        took.append(signum)

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_stop)
    started.touch()
    while not took:
        time.sleep(0.02)
    batch_end = time.monotonic() + 4.0  # the batch in flight: longer than the driver's FORWARD_GRACE_S
    while len(took) < 2 and time.monotonic() < batch_end:
        time.sleep(0.02)
    ended.write_text(f"{'aborted' if len(took) >= 2 else 'finished its batch'} after {len(took)} stop(s)")
    return {}

ex.run_task = training  # the forked worker runs it
ex.STOP_WAIT_S = ex.ABORT_WAIT_S = 1e6  # only the stops passed on end it: nothing is killed
try:
    ex.run_local([{"kind": "train"}], 1, lambda spec, result: None)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""


@pytest.mark.parametrize("stops,group,gap_s,took", [
    ((signal.SIGINT, signal.SIGTERM), False, 0.0, 2),  # kill -INT PID; kill PID
    ((signal.SIGTERM, signal.SIGTERM), False, 0.2, 2),  # kill PID; kill PID
    ((signal.SIGINT,), False, 0.0, 1),  # kill -INT PID
    ((signal.SIGINT,), True, 0.0, 1),  # the terminal's Ctrl-C
    ((signal.SIGINT, signal.SIGINT), True, 0.2, 2),  # the terminal's Ctrl-C, twice
    ((signal.SIGTERM,), True, 0.0, 1)],  # kill -TERM -PGID
    ids=["kill -INT PID; kill PID", "kill PID; kill PID", "kill -INT PID", "Ctrl-C", "Ctrl-C twice",
         "kill -TERM -PGID"])
def test_each_training_takes_as_many_stops_as_the_command_got_whatever_their_timing(tmp_path, stops, group, gap_s,
                                                                                  took):
    """Two stops to the command alone within FORWARD_GRACE_S of each other (`kill PID; kill PID`): the second
    replaced the first's pending top-up, and the worker, which had taken neither, was passed one Ctrl-C, not
    two: its training finished the whole batch in flight instead of aborting it (and, one batch longer than
    ABORT_WAIT_S, was killed without a checkpoint). Now each worker is topped up, one Ctrl-C at a time, to as
    many stops as the command got (two at most), and one that took them itself (the terminal's, the
    group's) still gets none more."""
    started, ended = tmp_path / "started", tmp_path / "ended"
    p = subprocess.Popen([sys.executable, "-c", COUNTS_ITS_STOPS, str(started), str(ended)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while not started.exists() and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert started.exists(), p.stderr.read()[-2000:] if p.poll() is not None else "the task did not start"
        for i, sig in enumerate(stops):
            if i:
                time.sleep(gap_s)
            if group:
                os.killpg(p.pid, sig)
            else:
                p.send_signal(sig)
        out, err = p.communicate(timeout=60)  # a hang guard
        _wait_until_the_group_ends(p, "the worker")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130 and out.strip() == "interrupted", (out, err[-2000:])
    assert ended.read_text() == f"{'aborted' if took == 2 else 'finished its batch'} after {took} stop(s)"


def test_workers_of_a_kill_9ed_command_checkpoint_and_exit_so_the_directory_is_free(tmp_path):
    """`kill -9` of gdm-experiment left its pool's workers running, re-parented: the idle one waited on the
    pool's queue for ever and the busy one trained on, both holding DIR/run.lock (inherited at the fork),
    so the rerun was refused, "in use by" the dead pid. Now each worker sees its driver gone, stops as one
    Ctrl-C stops it (the training checkpoints at its batch's end) and exits; the directory is free."""
    p, out, metrics = _start_long(tmp_path, "--workers", "2", baselines='["random"]')
    try:
        p.kill()  # the driver alone
        p.communicate(timeout=30)
        _wait_until_the_group_ends(p, "the workers of the killed command")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    import torch

    counters = torch.load(out / "train" / "plain" / "neutral" / "checkpoint.pt", weights_only=True)["state"]["counters"]
    rows = len(metrics.read_text().splitlines()) - 1
    assert counters["episodes_done"] == rows and rows % 4 == 0 and rows >= 8
    st = gdm_experiment(str(tmp_path / "long.toml"), "--out", str(out), "--status", "--json")
    assert st.returncode == 0 and json.loads(st.stdout)["running"] == "no", st.stderr[-2000:]


def test_an_error_in_a_worker_is_the_command_s_one_line_and_stops_the_running_training(tmp_path):
    """An error a task raises (here gdm-train's BusyError: another command trains that policy) could not
    be unpickled: the pool broke ("BrokenProcessPool", exit 1, the message lost). And the pool's shutdown
    waited for the trainings still running to end. Now the command ends in the error's line, exit 2, with
    the other training stopped (it would run for 100000 episodes)."""
    from train.runlock import hold

    cfg = tmp_path / "two.toml"
    cfg.write_text('name = "two"\ngases = ["neutral", "very_stable"]\ntrain_all = false\nenvironments = ["plain"]\n'
                   'train_config = "fast"\ntrain_episodes = 100000\ntest_episodes = 8\nbaselines = []\neval_batch = 8\n'
                   '[train_overrides]\nnum_envs = 4\ncheckpoint_every = 100000\nvalidate_every = 0\n')
    out = tmp_path / "out"
    busy = out / "train" / "plain" / "very_stable"
    busy.mkdir(parents=True)
    with hold(busy, "gdm-train"):  # returns at all only if the running training stopped (100000 episodes)
        p = gdm_experiment(str(cfg), "--out", str(out), "--workers", "2")
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 2 and "is in use by gdm-train" in last and "Traceback" not in p.stderr, p.stderr[-3000:]
    (rec,) = [json.loads(ln) for ln in (out / "invocations.jsonl").read_text().splitlines()]
    assert rec["tasks_done"] == 0


def test_a_ray_address_with_nothing_there_is_refused_at_once(tmp_path):
    """ray.init retried an address with nothing listening for minutes, printing warnings: check_ray_address
    refuses it before any work; a listening one, auto, ray:// and no address pass to ray.init."""
    import socket

    from train.experiment import check_ray_address

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    with pytest.raises(ConfigError, match="nothing answers there: Connection refused"):
        check_ray_address(f"127.0.0.1:{closed}")
    for bad in ("nonsense", "127.0.0.1:", ":6379", "127.0.0.1:70000"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            check_ray_address(bad)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        check_ray_address(f"127.0.0.1:{s.getsockname()[1]}")  # something answers: ray.init's to judge
    for fine in (None, "auto", "ray://127.0.0.1:10001"):
        check_ray_address(fine)
    out = tmp_path / "out"
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--engine", "ray", "--address", f"127.0.0.1:{closed}")
    assert p.returncode == 2 and "Traceback" not in p.stderr and not out.exists(), p.stderr[-2000:]
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--address", "auto")  # the local engine takes none
    assert p.returncode == 2 and "--engine ray with it" in p.stderr and not out.exists()


@RAY_GROUP
def test_ray_address_auto_with_no_cluster_is_one_line_exit_2(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'gdm-edge[dist]')")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    p = subprocess.run([sys.executable, "-c", "from train.experiment import cli; cli()", str(SMOKE), "--out",
                        str(tmp_path / "out"), "--engine", "ray", "--address", "auto"],
                       capture_output=True, text=True, timeout=300, env=env)
    if "Connecting to existing Ray cluster" in p.stderr:
        pytest.skip("a Ray cluster is running on this machine")
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert "invalid --address 'auto': expected a running Ray cluster" in p.stderr


@RAY_GROUP
def test_ray_engine_waits_for_a_cancelled_training_to_checkpoint(tmp_path):
    """A Ctrl-C in the Ray driver cancels the running training (a KeyboardInterrupt in the task, which
    gdm-train's Ctrl-C path turns into a checkpoint at a batch boundary) and waits for it: when run_ray
    raises, the checkpoint is on disk (the driver's exit then shuts Ray down, killing its workers)."""
    import _thread
    import threading

    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'gdm-edge[dist]')")
    from train.experiment import run_ray

    cfg = ExperimentConfig(name="long", gases=["neutral"], train_all=False, environments=["plain"], train_config="fast",
                           train_episodes=100000, test_episodes=8, baselines=[], eval_batch=8,
                           train_overrides={"num_envs": 4, "checkpoint_every": 100000, "validate_every": 0})
    trains, _ = plan(cfg, tmp_path, ROOT / "train" / "configs")
    d = Path(trains[0]["dir"])
    stop, lost = threading.Event(), []

    def ctrl_c_after_two_batches():
        while not stop.is_set():
            if (d / "metrics.csv").is_file() and len((d / "metrics.csv").read_text().splitlines()) >= 9:
                _thread.interrupt_main()
                # a Ctrl-C that never reaches run_ray would leave the test waiting for 100000 episodes:
                # fail within a minute instead (again, until it lands)
                while not stop.wait(60.0):
                    lost.append(time.monotonic())
                    _thread.interrupt_main()
                return
            time.sleep(0.1)

    # interrupt_main does nothing where SIGINT is ignored (conftest.py restores it for a suite started so)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    watcher = threading.Thread(target=ctrl_c_after_two_batches, daemon=True)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        watcher.start()
        with pytest.raises(KeyboardInterrupt):
            run_ray(trains, None, lambda spec, result: None, tick_s=0.5)
        assert (d / "checkpoint.pt").is_file()  # before Ray shuts down
    finally:
        stop.set()
        ray.shutdown()
    assert not lost, "the first Ctrl-C did not stop run_ray within 60 s"
    rows = len((d / "metrics.csv").read_text().splitlines()) - 1
    assert rows >= 8 and rows % 4 == 0  # the clean stop at a batch boundary


@SMOKE_GROUP
def test_status_says_what_is_done_and_writes_nothing(smoke, tmp_path, capsys):
    out, _ = smoke
    before = sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*"))
    assert experiment_main([str(SMOKE), "--out", str(out), "--status", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["trainings_done"] == "6/6" and got["evaluations_done"] == "28/28" and got["trainings_started"] == "none"
    assert got["trainings_time_left"].startswith("unknown")
    recs = [json.loads(ln) for ln in (out / "invocations.jsonl").read_text().splitlines()]
    assert got["invocations"] == len(recs) >= 1
    assert got["invocations_wall_s"] == round(sum(r["wall_s"] for r in recs), 1)
    assert sorted((p, p.stat().st_mtime_ns) for p in out.rglob("*")) == before  # nothing written
    fresh = tmp_path / "fresh"
    assert experiment_main([str(SMOKE), "--out", str(fresh), "--status", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["trainings_done"] == "0/6" and got["evaluations_done"] == "0/28" and got["invocations"] == 0
    assert not fresh.exists()


@pytest.mark.slow  # 33-55 s; the default run keeps CI near 15 min
def test_only_trains_the_named_policy_of_a_replicate_and_evaluates_what_is_trained(tmp_path):
    """--only ENV/GAS: that training runs (the others as with --no-train: left out with their evaluations),
    then the trained policy's and the baselines' evaluations; the report's command says --only; the same
    command again runs nothing; with its cache entry gone the training resumes its finished checkpoint (the
    model unchanged) and only its own evaluations run again; a name not in the grid, or --only with
    --no-train, is one line and exit 2."""
    conf, out = tmp_path / "t.toml", tmp_path / "out_seed3"
    conf.write_text('name = "t"\ngases = ["very_unstable", "neutral"]\n' + TINY)
    cmd = (str(conf), "--out", str(out), "--seed", "3", "--json")
    p = gdm_experiment(*cmd, "--only", "plain/neutral")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["tasks_run"] == 1 + 2 + 2  # the training, its 2 cells, greedy's 2
    model = out / "train" / "plain" / "neutral" / "model.pt"
    first = model.read_bytes()
    assert not (out / "train" / "plain" / "very_unstable").exists()
    res = json.loads((out / "results.json").read_text())
    assert res["only"] == ["plain/neutral"] and res["tasks"]["train/plain/neutral"]["task"]["seed"] == 3
    tasks = res["tasks"]
    assert tasks["train/plain/neutral"]["result"]["episodes"] == 16 and tasks["train/plain/very_unstable"]["result"] is None
    assert tasks["eval/plain/trained:neutral/very_unstable"]["result"] is not None
    assert tasks["eval/plain/trained:very_unstable/neutral"]["result"] is None
    assert f"--out {out} --seed 3 --only plain/neutral`" in (out / "RESULTS.md").read_text()
    assert [r.get("only") for r in res["invocations"]] == [["plain/neutral"]]
    p = gdm_experiment(*cmd, "--only", "plain/neutral")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0 and model.read_bytes() == first, p.stderr[-2000:]
    (out / "tasks" / "train" / "plain" / "neutral.json").unlink()
    p = gdm_experiment(*cmd, "--only", "plain/neutral")
    assert p.returncode == 0, p.stderr[-2000:]
    assert json.loads(p.stdout)["tasks_run"] == 1 + 2 and model.read_bytes() == first
    for bad in (("--only", "plain/all"), ("--only", "plain/neutral", "--no-train")):
        p = gdm_experiment(*cmd, *bad)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "plain/very_unstable, plain/neutral" in gdm_experiment(*cmd, "--only", "plain/all").stderr


def test_a_rerender_that_runs_nothing_keeps_the_flags_of_the_run_that_did_the_work(tmp_path):
    """results.json (and so the report's command) after a run with 0 tasks: the earlier run's --no-train and
    --only, whichever flags the re-render had."""
    from train.experiment import save_results

    (tmp_path / "results.json").write_text(json.dumps({"no_train": False, "workers": 2, "wall_s_total": 5.0}))
    save_results(tmp_path, {"no_train": False, "only": ["plain/all"], "workers": 1}, 1.0, 0)
    got = json.loads((tmp_path / "results.json").read_text())
    assert "only" not in got and got["workers"] == 2 and got["wall_s_total"] == 5.0
    (tmp_path / "results.json").write_text(json.dumps({"no_train": False, "only": ["plain/all"], "wall_s_total": 5.0}))
    save_results(tmp_path, {"no_train": True}, 1.0, 0)
    got = json.loads((tmp_path / "results.json").read_text())
    assert got["only"] == ["plain/all"] and got["no_train"] is False
    save_results(tmp_path, {"no_train": True}, 2.0, 3)  # a run that did work: its own flags
    got = json.loads((tmp_path / "results.json").read_text())
    assert "only" not in got and got["no_train"] is True and got["wall_s_total"] == 7.0


def test_a_shipped_config_is_found_by_name_from_any_directory(tmp_path, monkeypatch, capsys):
    """A pip install has no checkout: `gdm-experiment smoke` and `gdm-train --config fast` find the
    shipped presets; a file of that name in the working directory, or any path with a directory, wins."""
    from train.experiment import main
    from train.train_config import CONFIG_DIR, config_path

    monkeypatch.chdir(tmp_path)
    assert config_path("smoke", "experiment_") == config_path("experiment_smoke.toml", "experiment_") \
        == CONFIG_DIR / "experiment_smoke.toml"
    assert config_path("fast") == config_path("fast.toml") == CONFIG_DIR / "fast.toml"
    # gdm-train's presets have no prefix: not found, and a bare name's refusal lists the shipped presets
    with pytest.raises(InputFileError, match=r"smoke: config file not found, and no shipped preset of that "
                                             r"name \(fast, paper; "):
        config_path("smoke")
    with pytest.raises(InputFileError, match=r"no shipped preset of that name \(fast_obstacle, fast_plain, paper, "
                                             r"paper_plain, smoke; .*experiment_NAME\.toml\)"):
        config_path("smok", "experiment_")
    (tmp_path / "fast.toml").write_text("episodes = 5\n")
    assert config_path("fast.toml") == Path("fast.toml")
    assert config_path("sub/fast.toml") == Path("sub/fast.toml")
    assert main(["smoke", "--out", str(tmp_path / "o"), "--status", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["trainings_done"] == "0/6"


@pytest.mark.parametrize("fields, name", [({"environments": ["plain", "plain"]}, "environments"),
                                          ({"workers": -1}, "workers"), ({"workers": 2.5}, "workers")])
def test_a_config_the_pool_would_choke_on_is_refused(fields, name):
    """Two identical trainings of one policy hit each other's lock inside the pool; workers = -1 was the
    pool's own ValueError traceback."""
    with pytest.raises(ConfigError, match=name):
        ExperimentConfig(**fields)


def test_a_typo_in_the_all_types_overrides_is_refused_by_the_plan_not_in_a_worker(tmp_path):
    cfg = ExperimentConfig(gases=("neutral",), environments=("plain",), train_config="fast",
                           all_types_overrides={"bogus_field": 1})
    with pytest.raises(ConfigError, match="bogus_field"):
        plan(cfg, tmp_path / "out", tmp_path)


def test_ray_tasks_get_their_files_at_absolute_paths(tmp_path, monkeypatch):
    """A Ray cluster's workers run in the cluster's working directory: a relative --out put the trainings
    there, out of the driver's sight (no model.pt for its stale-training checks, the gdm-train locks
    outside DIR). The spec the task gets is absolute; the one cached, and its key, stay as they were."""
    from train.experiment import located, task_key

    monkeypatch.chdir(tmp_path)
    spec = {"kind": "eval", "policy": "trained:neutral", "dir": "rel/train/plain/neutral",
            "model": "rel/train/plain/neutral/model.pt", "seed": 0}
    abs_spec = located(spec)
    assert abs_spec["dir"] == str(tmp_path / "rel/train/plain/neutral")
    assert abs_spec["model"] == str(tmp_path / "rel/train/plain/neutral/model.pt")
    assert spec["dir"] == "rel/train/plain/neutral" and task_key(abs_spec) == task_key(spec)


@pytest.mark.slow  # ~10-25 s: the default run stays near 15 min
def test_a_model_pt_of_another_training_beside_the_checkpoint_is_made_again_from_it(tmp_path):
    """A model.pt trained otherwise (here another seed) put in a finished training's folder: the grid said
    "training it again" but resumed the finished checkpoint, which trained and wrote nothing, so every
    rerun said so again and the report showed the policy as not trained. Now the training's own model
    is written again from its checkpoint, evaluated, and the next run has nothing to do."""
    import torch

    conf, out, first, _ = _tiny_with_preset(tmp_path, "")
    model = out / "train" / "plain" / "very_unstable" / "model.pt"
    own = torch.load(model, weights_only=True)
    other = {**own, "config": {**own["config"], "train": {**own["config"]["train"], "seed": 1}}}
    torch.save(other, model)
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 2, p.stderr[-2000:]  # the training, its evaluation
    assert "trained otherwise than the task trains now (seed: 1 → 0)" in p.stderr
    back = torch.load(model, weights_only=True)
    assert back["config"]["train"]["seed"] == 0
    assert all(torch.equal(back["state_dict"][k], v) for k, v in own["state_dict"].items())
    res = json.loads((out / "results.json").read_text())["tasks"]
    assert "eval/plain/trained:very_unstable/very_unstable" in res
    p = gdm_experiment(str(conf), "--out", str(out), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0, p.stderr[-2000:]


@SMOKE_GROUP
def test_a_re_render_names_the_versions_that_computed_the_numbers(smoke, tmp_path):
    """A re-render that ran nothing stamped the report with the current gdm-edge and Python, not those
    of the run whose numbers it shows; and results.json is replaced whole (a kill mid-write left a torn
    file, which then made the folder "not a gdm-experiment results file")."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(smoke[0], out)
    res = json.loads((out / "results.json").read_text())
    res.update(package_version="0.0.9", python="3.10.4")
    (out / "results.json").write_text(json.dumps(res))
    p = gdm_experiment(str(SMOKE), "--out", str(out), "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["tasks_run"] == 0, p.stderr[-2000:]
    assert "gdm-edge 0.0.9, Python 3.10.4" in (out / "RESULTS.md").read_text()
    assert json.loads((out / "results.json").read_text())["package_version"] == "0.0.9"
    assert not list(out.glob("results.json.tmp"))


@pytest.mark.slow  # ~10-25 s: the default run stays near 15 min
def test_status_counts_what_the_next_run_keeps_after_a_config_change(tmp_path):
    """After an edit that retrains a policy, --status counted its old evaluations as done and showed its
    old metrics.csv as a training ~0 min from the end; the next run drops both and trains afresh."""
    conf, out, _, _ = _tiny_with_preset(tmp_path, "")

    def status():
        p = gdm_experiment(str(conf), "--out", str(out), "--status", "--json")
        assert p.returncode == 0, p.stderr[-2000:]
        return json.loads(p.stdout)

    before = status()
    done, total = map(int, before["evaluations_done"].split("/"))
    assert done == total and before["trainings_done"] == "1/1"
    (tmp_path / "my.toml").write_text((tmp_path / "my.toml").read_text().replace("lr = 0.001", "lr = 0.05", 1))
    after = status()
    assert after["trainings_done"] == "0/1" and after["trainings_started"] == "none", after
    assert after["evaluations_done"] == f"{total - 1}/{total}", after  # the policy's one test type: not kept


def test_time_left_during_a_training_s_first_batch_has_no_pace_yet(tmp_path):
    """The rows of one batch share its wall_s: during a fast.toml training's first batch (32 rows, one
    time) the pace was 0 s per episode, and --status died of a ZeroDivisionError."""
    from train.experiment import trainings_progress

    cfg = ExperimentConfig(name="t", gases=("neutral",), train_all=False, environments=("plain",),
                           train_config="fast", train_episodes=300)
    trains, _ = plan(cfg, tmp_path, SMOKE.parent)
    d = Path(trains[0]["dir"])
    d.mkdir(parents=True)
    (d / "metrics.csv").write_text("episode,reward,wall_s\n" + "".join(f"{k},1.0,41.5\n" for k in range(32)))
    assert trainings_time_left(trains, 1) is None
    assert trainings_progress(trains) == "plain/neutral 32/300 ep"


def test_a_task_s_log_lines_name_the_task_once(monkeypatch):
    """Trainings side by side share one stderr: each line a task's process logs while the task runs
    begins with its id ("train/plain/neutral: validation at episode 32: ..."), once, though the root
    logger has two handlers; lines before and after it are left as they are."""
    import io
    import logging

    import train.experiment as ex

    streams = [io.StringIO(), io.StringIO()]
    handlers = [logging.StreamHandler(s) for s in streams]
    root = logging.getLogger()
    for h in handlers:
        root.addHandler(h)
    log = logging.getLogger("train.train_cli")
    monkeypatch.setattr(log, "level", logging.INFO)
    monkeypatch.setattr(ex, "_run_task", lambda spec: log.info("validation at episode %d", 32) or {"ok": 1})
    try:
        log.warning("before")
        spec = {"kind": "train", "env": "plain", "gas": "neutral"}
        assert ex.run_task(spec) == {"ok": 1}
        log.warning("after")
    finally:
        for h in handlers:
            root.removeHandler(h)
    for s in streams:
        assert s.getvalue().splitlines() == ["before", "train/plain/neutral: validation at episode 32", "after"]
