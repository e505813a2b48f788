"""Bad config values are one ConfigError naming the field, at build time, not a traceback (or an
allocation of terabytes, or a hang) once the work starts.  Each case below was a traceback or a hang
before (found by a bad-input audit, 2026-12-21)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from gdm_edge.config import build
from gdm_edge.env import EnvConfig
from gdm_edge.errors import ConfigError
from gdm_edge.grid import MAX_GRID, Grid
from train.train_config import QNetConfig, TrainConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("data, field", [
    ({"grid_size": math.inf}, "grid_size"),            # int(inf): OverflowError
    ({"grid_size": math.nan}, "grid_size"),            # int(nan): ValueError
    ({"grid_size": MAX_GRID + 1}, "grid_size"),        # a cells x cells GP of terabytes
    ({"budget": 10 ** 9}, "budget"),
    ({"gp": "x"}, "gp"),                               # a table expected
    ({"gp": {"beta": 1e300}}, "gp.beta"),              # -4 beta^2 overflows
    ({"gp": {"length_scale": 1e308}}, "gp.length_scale"),
    ({"gp": {"candidates": [1.0, 1e300]}}, "gp.candidates"),
    ({"gp": {"length_scale": 1e-200}}, "gp.length_scale"),  # its square underflows: a NaN kernel
    ({"gp": {"candidates": [1e-200, 1.0]}}, "gp.candidates"),  # ... which 'fit' picked (argmax of NaN)
    ({"gp": {"beta": 1e-200}}, "gp.beta"),
    ({"gp": {"noise": 1e-16}}, "gp.noise"),              # beta²/noise 1e16: a wrong Cholesky, a wrong ell
    ({"gp": {"beta": 1e6, "noise": 1e-4}}, "gp.noise"),
    ({"plume": {"source_margin_cells": -5.0}}, "plume.source_margin_cells"),  # indexed off the grid
    ({"plume": {"source_margin_cells": math.nan}}, "plume.source_margin_cells"),
    ({"plume": {"wind_dir_deg": math.inf}}, "plume.wind_dir_deg"),            # math domain error
    ({"plume": {"z_max_m": math.inf}}, "plume.z_max_m"),
    ({"plume": {"z_max_m": 1e12}}, "plume.z_step_m"),  # 2e12 z levels
])
def test_env_config_limits(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        build(EnvConfig, data)


@pytest.mark.parametrize("data, field", [
    ({"qnet": {"conv1_channels": 0}}, "qnet.conv1_channels"),
    ({"qnet": {"conv2_channels": -1}}, "qnet.conv2_channels"),
    ({"qnet": {"hidden": [-1]}}, "qnet.hidden"),
    ({"qnet": {"padding": 100000}}, "qnet.padding"),    # a hang building huge tensors
    ({"qnet": {"padding": -1}}, "qnet.padding"),
    ({"seed": 10 ** 20}, "seed"),                       # torch.manual_seed: Overflow when unpacking long long
    ({"seed": 2 ** 63 - 1}, "seed"),                    # so was 2·seed + 2 of the largest int64
    ({"seed": -1}, "seed"),
    ({"threads": 10 ** 11}, "threads"),                 # torch.set_num_threads crashes
    ({"episodes": math.inf}, "episodes"),
    ({"rolling_window": 10 ** 30}, "rolling_window"),   # an OverflowError after the whole training
    ({"buffer_capacity": 10 ** 12}, "buffer_capacity"), # 3 PB of replay
    ({"validate_episodes": 10 ** 30}, "validate_episodes"),
    ({"updates_per_step": 1e6}, "updates_per_step"),    # hours per episode
    ({"learning_starts": 20001}, "learning_starts"),   # more than the replay holds: no update, ever
])
def test_train_config_limits(data, field):
    with pytest.raises(ConfigError, match=field):
        build(TrainConfig, data)


def test_the_limits_leave_the_paper_s_and_the_tests_configs_alone():
    build(TrainConfig, {})
    assert QNetConfig(hidden=[32]).hidden == (32,)  # a TOML list becomes the tuple the network reads
    build(EnvConfig, {"grid_size": MAX_GRID, "budget": 77})
    assert Grid(2).size == 2 and Grid(128).size == 128  # a plume's field may be larger than a GP maps


def test_lawnmower_on_a_grid_whose_sweep_is_one_cell_ends(tmp_path):
    """On a 2x2 grid the sweep's one lane holds one cell beside the start: the back-and-forth looked
    for another forever.  Run in a subprocess so that the old hang fails the test instead of the run."""
    code = ("from gdm_edge.grid import Grid; from train.baselines import lawnmower_actions; "
            "a = lawnmower_actions(Grid(2), (0, 0), 77, 4); print(len(a), sorted(set(a.tolist())))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    n, acts = p.stdout.split(maxsplit=1)
    assert int(n) == 77 and json.loads(acts)  # every step has an action


@pytest.mark.parametrize("args, needle", [
    (["--seed", "-1"], "--seed"),                      # numpy: expected non-negative integer
    (["--threads", str(10 ** 11)], "--threads"),
    (["--device", "foo"], "invalid device 'foo'"),     # torch's own RuntimeError
    (["--policy", "lawnmower", "--grid-size", "2"], None),  # a hang: now it runs
    (["--batch-size", str(10 ** 10)], None),               # a batch of 10**10 was allocated for 2 episodes
])
def test_gdm_eval_flags(args, needle):
    argv = {"--policy": "random", "--episodes": "2"}
    for i in range(0, len(args), 2):
        argv[args[i]] = args[i + 1]
    p = subprocess.run([sys.executable, "-c", "from train.eval_cli import cli; cli()",
                        *[x for kv in argv.items() for x in kv], "--no-progress", "--json"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert "Traceback" not in p.stderr, p.stderr[-2000:]
    if needle is None:
        assert p.returncode == 0 and json.loads(p.stdout)["metrics"]["unique_cells"]["mean"] >= 2
    else:
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr


def test_an_env_that_is_not_a_table_in_a_config_file_is_one_line(tmp_path):
    (tmp_path / "c.toml").write_text("env = [1, 2]\n")
    p = subprocess.run([sys.executable, "-c", "from train.eval_cli import cli; cli()", "--policy", "random",
                        "--episodes", "2", "--config", str(tmp_path / "c.toml")],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "a table of EnvConfig fields" in p.stderr, p.stderr


def test_gdm_eval_per_episode_never_replaces_a_pipe(tmp_path):
    """--per-episode onto a named pipe (or /dev/null, as root) with --overwrite: its atomic rename replaced
    the pipe with a regular file; now refused before the episodes."""
    import os
    import stat

    os.mkfifo(tmp_path / "p.csv")
    p = subprocess.run([sys.executable, "-c", "from train.eval_cli import cli; cli()", "--policy", "random", "--episodes",
                        "2", "--per-episode", str(tmp_path / "p.csv"), "--overwrite", "--no-progress"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 2 and "p.csv: not a regular file" in p.stderr, p.stderr
    assert stat.S_ISFIFO(os.stat(tmp_path / "p.csv").st_mode)


@pytest.mark.parametrize("cli, args, needle", [
    ("train.experiment", ["EXP", "--out", "OUT", "--workers", "-1"], "--workers"),  # ProcessPoolExecutor's ValueError
    ("train.experiment", ["EXP", "--out", "OUT", "--report", "/proc/no/r.md"], "cannot write there"),  # at the end, before
    ("train.experiment", ["BADEXP", "--out", "OUT"], "invalid train_overrides 5: expected a table"),  # TypeError
    ("train.demo", ["--out", "OUT", "--gas", "zz"], "invalid gas 'zz'"),       # a 15 s wait, then "map failed"
    ("train.demo", ["--out", "OUT", "--speedup", "nan"], "--speedup"),
    ("train.demo", ["--out", "AFILE"], "not usable as an output directory"),   # FileExistsError
    ("gdm_edge.fly_cli", ["--dry-run", "--model", "MODEL", "--log", "OUT/f.jsonl", "--seed", "-1"], "--seed"),
    ("gdm_edge.fly_cli", ["--dry-run", "--model", "MODEL", "--log", "OUT/f.jsonl", "--cell-size", "1e308"],
     "cell_size_m"),                                                            # an infinite setpoint: FenceViolation
])
def test_more_bad_flags_are_one_line_exit_2(tmp_path, tiny_onnx, cli, args, needle):
    if cli == "gdm_edge.fly_cli" and not Path("/proc/self").exists():
        pytest.skip("needs Linux")
    (tmp_path / "afile").write_text("x")
    smoke = (ROOT / "train" / "configs" / "experiment_smoke.toml").read_text()
    (tmp_path / "bad.toml").write_text("train_overrides = 5\n" + smoke[:smoke.index("[train_overrides]")])
    subs = {"EXP": str(ROOT / "train" / "configs" / "experiment_smoke.toml"), "BADEXP": str(tmp_path / "bad.toml"),
            "OUT": str(tmp_path / "out"), "AFILE": str(tmp_path / "afile"), "MODEL": str(tiny_onnx)}
    argv = [subs.get(a, a.replace("OUT", str(tmp_path / "out"))) for a in args]
    p = subprocess.run([sys.executable, "-c", f"from {cli} import cli; cli()", *argv], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr[-2000:]
    assert not (tmp_path / "out").exists()  # nothing started


NO_TORCH = ("import sys, importlib; from gdm_edge.cli import run; m = importlib.import_module(sys.argv[1]); "
            "rc = run(m.main, sys.argv[3:], sys.argv[2]); assert 'torch' not in sys.modules, 'torch imported'; sys.exit(rc)")


@pytest.mark.parametrize("module, prog, args, needle", [
    ("train.train_cli", "gdm-train", ["--gas", "nitrogen", "--out", "OUT"], "invalid gas 'nitrogen'"),
    ("train.train_cli", "gdm-train", ["--episodes", "0", "--out", "OUT"], "--episodes"),
    ("train.train_cli", "gdm-train", ["--config", "no_such_preset", "--out", "OUT"], "no_such_preset"),
    ("train.eval_cli", "gdm-eval", ["--policy", "greedy", "--gas", "nitrogen"], "invalid gas 'nitrogen'"),
    ("train.eval_cli", "gdm-eval", ["--policy", "greedy", "--episodes", "0"], "--episodes"),
    ("export.cli", "gdm-export", ["MODEL", "-o", "EXISTING"], "exists and is not a gdm-export ONNX model"),
    ("export.cli", "gdm-export", ["MODEL", "-o", "EXISTING", "--overwrite"], "exists and is not a gdm-export ONNX model"),
    ("export.cli", "gdm-export", ["MODEL", "-o", "model.txt"], "a path ending in .onnx"),
])
def test_a_bad_flag_is_refused_before_torch_is_imported(tmp_path, module, prog, args, needle):
    """A typo is said at once: torch's import (about 2 s here, more on a small board) came first in gdm-train,
    gdm-eval and gdm-export, so every refused flag waited for it (and the suite's many one-line checks did)."""
    (tmp_path / "existing.onnx").write_bytes(b"x")
    subs = {"OUT": str(tmp_path / "run"), "MODEL": str(tmp_path / "model.pt"), "EXISTING": str(tmp_path / "existing.onnx")}
    p = subprocess.run([sys.executable, "-c", NO_TORCH, module, prog, *(subs.get(a, a) for a in args)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and needle in p.stderr, p.stderr[-2000:]
    assert "torch imported" not in p.stderr and not (tmp_path / "run").exists()
