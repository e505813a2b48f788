"""No command writes over its own input, and --overwrite replaces only a file of the command's own kind.

An output that is the same file as an input (the path itself, a symlink, ``./``) is refused, exit 2, in
one line, with nothing touched: ``gdm-fly --model m.onnx --log m.onnx --overwrite`` made the model a
flight log. And ``--overwrite`` replaces a flight log, a truth file, a per-episode CSV, a gdm-export model,
never a file of another kind, which is named (``gdm_edge.cli.seems_to_be``)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "train" / "models" / "fast_neutral.pt"


def cli(module, *args, cwd=None):
    return subprocess.run([sys.executable, "-c", f"from {module} import cli; cli()", *args],
                          capture_output=True, text=True, timeout=600, cwd=cwd)


def one_line_exit_2(p, needle):
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr[-2000:]
    assert len(lines) == 1 and needle in lines[0], p.stderr[-2000:]


@pytest.fixture
def files(tmp_path, tiny_onnx):
    """A model of each kind, a flight log, a truth file, a config, notes: the files a slip could name."""
    f = {"onnx": tmp_path / "m.onnx", "pt": tmp_path / "m.pt", "log": tmp_path / "f.jsonl",
         "truth": tmp_path / "t.json", "toml": tmp_path / "c.toml", "md": tmp_path / "notes.md",
         "csv": tmp_path / "metrics.csv", "bin": tmp_path / "b.bin", "empty": tmp_path / "e"}
    shutil.copy(tiny_onnx, f["onnx"])
    shutil.copy(SHIPPED, f["pt"])
    f["log"].write_text(json.dumps({"kind": "header", "format": "gdm-edge/flight-log/1", "grid_size": 16}) + "\n")
    f["truth"].write_text(json.dumps({"format": "gdm-sim-truth/1", "seed": 1}))
    f["toml"].write_text("# a config\nseed = 3\n")
    f["md"].write_text("# Notes\n\nmine\n")
    f["csv"].write_text("episode,reward,mse\n1,2.0,0.5\n")
    f["bin"].write_bytes(bytes(range(256)))
    f["empty"].write_bytes(b"")
    return f


def test_seems_to_be_names_the_files_a_slip_could_give_as_an_output(files):
    from gdm_edge.cli import seems_to_be

    assert {k: seems_to_be(p) for k, p in files.items()} == {
        "onnx": "a gdm-export ONNX model", "pt": "a torch checkpoint", "log": "a flight log",
        "truth": "a gdm-sim-truth/1 file", "toml": "a TOML file", "md": "a Markdown file",
        "csv": "a CSV file with columns episode,reward,mse", "bin": "binary data", "empty": "an empty file"}


def test_same_file_sees_through_symlinks_and_dot_paths(files, tmp_path, monkeypatch):
    from gdm_edge.cli import same_file

    monkeypatch.chdir(tmp_path)
    os.symlink(files["onnx"], tmp_path / "link.jsonl")
    (tmp_path / "sub").mkdir()
    assert same_file("m.onnx", "./sub/../m.onnx")
    assert same_file("link.jsonl", files["onnx"]) and not same_file("m.onnx", "m.pt")
    assert not same_file("m.onnx", "not_there.jsonl")


# -- gdm-fly ------------------------------------------------------------------------------------------


def test_fly_refuses_its_model_as_the_log_even_with_overwrite(files, tmp_path):
    model = files["onnx"]
    before = model.read_bytes()
    os.symlink(model, tmp_path / "link.jsonl")
    (tmp_path / "sub").mkdir()
    # the model's own name is no log's (.jsonl): refused for that first; through a .jsonl link, as the same file
    for log, said in ((str(model), "expected a JSON-lines flight log ending in .jsonl"),
                      ("./m.onnx", "expected a JSON-lines flight log ending in .jsonl"),
                      (str(tmp_path / "link.jsonl"), "is this command's --model input"),
                      ("./sub/../link.jsonl", "is this command's --model input")):
        p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(model), "--log", log, "--overwrite", cwd=tmp_path)
        one_line_exit_2(p, said)
        assert model.read_bytes() == before


def test_a_log_cut_short_by_a_crash_is_still_a_flight_log(files, tmp_path):
    from gdm_edge.cli import json_format
    from gdm_edge.flightlog import is_flight_log

    cut = tmp_path / "crashed.jsonl"
    cut.write_bytes(files["log"].read_bytes()[:60])  # even the header's line cut, after its format
    assert is_flight_log(files["log"]) and is_flight_log(cut)
    assert json_format(cut.read_bytes()) == "gdm-edge/flight-log/1"
    assert not any(is_flight_log(files[k]) for k in ("onnx", "pt", "truth", "toml", "md", "csv", "bin", "empty"))


@pytest.mark.parametrize("kind", ["onnx", "truth", "md", "bin"])
def test_fly_overwrite_replaces_only_a_flight_log(files, tmp_path, kind):
    what = {"onnx": "a gdm-export ONNX model", "truth": "a gdm-sim-truth/1 file", "md": "a text file beginning '# Notes'",
            "bin": "binary data"}
    # not the --model itself: another model, a truth, notes, under a log's name (another name is refused for that)
    victim = tmp_path / "victim.jsonl"
    shutil.copy(files[kind], victim)
    before = victim.read_bytes()
    for extra in ((), ("--overwrite",)):
        p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(files["onnx"]), "--log", str(victim), *extra)
        one_line_exit_2(p, f"{victim}: exists and is not a flight log (it seems to be {what[kind]}): "
                           "--overwrite replaces only a flight log; pass another --log")
        assert victim.read_bytes() == before


def test_fly_overwrite_replaces_a_log_a_crashed_flight_cut_short(files, tmp_path):
    log = tmp_path / "flight.jsonl"
    p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(files["onnx"]), "--log", str(log), "--budget", "3")
    assert p.returncode == 0, p.stderr
    text = log.read_text()
    log.write_text(text[: text.index("\n") + 40])  # the header and half a step: the flight's process was killed
    p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(files["onnx"]), "--log", str(log), "--budget", "3")
    one_line_exit_2(p, "exists (a flight log of 0 steps")
    p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(files["onnx"]), "--log", str(log), "--budget", "3",
            "--overwrite")
    assert p.returncode == 0, p.stderr
    assert log.read_text().count("\n") == len(text.splitlines())  # the new flight's whole log


# -- gdm-sim ------------------------------------------------------------------------------------------


def test_a_truth_file_is_told_by_its_format(files):
    from firmware_sim.truth import is_truth

    assert is_truth(files["truth"])
    assert not any(is_truth(files[k]) for k in ("onnx", "pt", "log", "toml", "md", "csv", "bin", "empty"))


def test_sim_truth_out_is_json_never_its_config_and_overwrite_replaces_only_a_truth(files, tmp_path):
    base = ("--connection", "udpin:127.0.0.1:0", "--speedup", "50", "--max-time", "1")
    one_line_exit_2(cli("firmware_sim.cli", *base, "--truth-out", str(files["onnx"]), "--overwrite"),
                    "invalid --truth-out")
    os.symlink(files["toml"], tmp_path / "c.json")
    one_line_exit_2(cli("firmware_sim.cli", *base, "--config", str(files["toml"]), "--truth-out",
                        str(tmp_path / "c.json"), "--overwrite"), "is this command's --config input")
    model = tmp_path / "v2.json"  # a model under a truth's name
    shutil.copy(files["onnx"], model)
    for extra in ((), ("--overwrite",)):
        one_line_exit_2(cli("firmware_sim.cli", *base, "--truth-out", str(model), *extra),
                        f"{model}: exists and is not a gdm-sim truth file (it seems to be a gdm-export ONNX model): "
                        "--overwrite replaces only a gdm-sim truth file; pass another --truth-out")
    assert model.read_bytes() == files["onnx"].read_bytes() and files["toml"].read_text() == "# a config\nseed = 3\n"


# -- gdm-eval -----------------------------------------------------------------------------------------


def test_eval_refuses_its_policy_as_the_per_episode_file(files, tmp_path):
    victim = files["pt"]
    os.symlink(victim, tmp_path / "link.csv")
    for out in (str(victim), str(tmp_path / "link.csv")):
        p = cli("train.eval_cli", "--policy", str(victim), "--episodes", "8", "--per-episode", out, "--overwrite",
                "--no-progress")
        one_line_exit_2(p, "is this command's --policy input")
    assert victim.read_bytes() == SHIPPED.read_bytes() and (tmp_path / "link.csv").is_symlink()
    p = cli("train.eval_cli", "--policy", "greedy", "--episodes", "8", "--config", str(files["toml"]),
            "--per-episode", str(files["toml"]), "--overwrite", "--no-progress")
    one_line_exit_2(p, "is this command's --config input")


def test_eval_per_episode_is_a_csv_and_overwrite_replaces_only_a_per_episode_file(files, tmp_path):
    base = ("--policy", "greedy", "--episodes", "4", "--batch-size", "4", "--no-progress")
    one_line_exit_2(cli("train.eval_cli", *base, "--per-episode", str(tmp_path / "eps.txt")),
                    "invalid --per-episode")
    assert not (tmp_path / "eps.txt").exists()
    other = files["csv"]  # a CSV of other columns (a training's metrics.csv)
    before = other.read_bytes()
    one_line_exit_2(cli("train.eval_cli", *base, "--per-episode", str(other), "--overwrite"),
                    f"{other}: exists and is not a gdm-eval per-episode CSV (it seems to be a CSV file with columns "
                    "episode,reward,mse): --overwrite replaces only a gdm-eval per-episode CSV; pass another "
                    "--per-episode")
    assert other.read_bytes() == before
    own = tmp_path / "eps.csv"
    assert cli("train.eval_cli", *base, "--per-episode", str(own)).returncode == 0
    assert cli("train.eval_cli", *base, "--seed", "1", "--per-episode", str(own), "--overwrite").returncode == 0
    assert own.read_text().splitlines()[1].split(",")[:2] == ["0", "1"]  # the new run's rows


# -- gdm-export ---------------------------------------------------------------------------------------


def test_export_refuses_its_model_as_the_output(files, tmp_path):
    link = tmp_path / "link.onnx"
    os.symlink(files["pt"], link)
    for args in ((str(files["onnx"]),), (str(files["pt"]), "-o", str(link))):  # the default -o of m.onnx is m.onnx
        one_line_exit_2(cli("export.cli", *args, "--overwrite"), "is this command's MODEL input")
    assert files["pt"].read_bytes() == SHIPPED.read_bytes() and link.is_symlink()


# -- gdm-map, gdm-train, gdm-demo ---------------------------------------------------------------------


def test_map_never_draws_over_its_log(files, tmp_path):
    log = tmp_path / "flight.png"  # a log renamed as a figure: the default figure, LOG.png, was the log
    p = cli("gdm_edge.fly_cli", "--dry-run", "--model", str(files["onnx"]), "--log", str(log.with_suffix(".jsonl")),
            "--budget", "5")
    assert p.returncode == 0, p.stderr
    log.with_suffix(".jsonl").rename(log)  # gdm-fly writes a log only as .jsonl
    before = log.read_bytes()
    one_line_exit_2(cli("gdm_edge.map_cli", str(log)), "is this command's LOG input")
    os.symlink(log, tmp_path / "fig.png")
    one_line_exit_2(cli("gdm_edge.map_cli", str(log), "-o", str(tmp_path / "fig.png")), "is this command's LOG input")
    assert log.read_bytes() == before


def test_train_refuses_a_config_in_its_out_that_it_would_write_over(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    cfg = out / "config.toml"
    cfg.write_text("# my settings\nepisodes = 2\n")
    for extra in ((), ("--overwrite",)):
        p = cli("train.train_cli", "--config", str(cfg), "--out", str(out), "--no-progress", *extra)
        one_line_exit_2(p, "is this command's --config input")
    assert cfg.read_text() == "# my settings\nepisodes = 2\n" and [x.name for x in out.iterdir()] == ["config.toml"]


def test_demo_refuses_a_model_named_as_one_of_its_outputs(tmp_path):
    out = tmp_path / "demo"
    out.mkdir()
    model = out / "map.png"  # removed by --overwrite as the previous demo's figure
    shutil.copy(SHIPPED, model)
    one_line_exit_2(cli("train.demo", "--model", str(model), "--out", str(out), "--overwrite"),
                    "is this command's --model input")
    assert model.read_bytes() == SHIPPED.read_bytes()


# -- gdm-experiment --report --------------------------------------------------------------------------


def test_experiment_report_is_markdown_text_and_never_the_config(files, tmp_path):
    cfg = tmp_path / "one.toml"
    cfg.write_text('name = "one"\ngases = ["very_unstable"]\ntrain_all = false\nenvironments = ["plain"]\n'
                   'train_config = "fast"\ntrain_episodes = 16\ntest_episodes = 8\nbaselines = ["greedy"]\n'
                   'eval_batch = 8\n')
    text = cfg.read_text()
    md_cfg = tmp_path / "cfg.md"  # a config under a report's name
    shutil.copy(cfg, md_cfg)
    binary = tmp_path / "model.md"
    shutil.copy(files["onnx"], binary)
    for config, report, needle in ((cfg, cfg, "is this command's CONFIG input"),
                                   (md_cfg, md_cfg, "is this command's CONFIG input"),
                                   (cfg, files["onnx"], "invalid --report"),
                                   (cfg, binary, "model.md: is not UTF-8 text (it seems to be a gdm-export ONNX "
                                                 "model); pass another --report")):
        p = cli("train.experiment", str(config), "--out", str(tmp_path / "out"), "--report", str(report),
                "--no-train", "--json")
        one_line_exit_2(p, needle)
        assert not (tmp_path / "out").exists()  # refused before any work
    assert cfg.read_text() == text == md_cfg.read_text() and binary.read_bytes() == files["onnx"].read_bytes()


# -- scripts/*.py --report -----------------------------------------------------------------------------

SCRIPT_REPORTS = {  # each script writing a Markdown section: its flag and the arguments it needs besides
    "gp_mode_study": ("--out", []), "length_scale_oracle": ("--report", []), "paired_compare": ("--report", ["x"]),
    "path_oracle": ("--report", []), "results_baselines": ("--out", []), "results_seeds": ("--report", ["x"]),
    "results_summary": ("--report", ["x"]), "results_training": ("--report", []),
    "reward_alignment": ("--report", []), "reward_criteria": ("--report", []),
    "seed_selection": ("--report", ["a=x.pt", "--out", "o"]), "selection_study": ("--report", ["x", "--out", "o"]),
}


def script(name, *args, cwd):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / f"{name}.py"), *args], capture_output=True,
                          text=True, timeout=600, cwd=cwd)


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "scripts").glob("*.py")
                                         if "replace_section(" in p.read_text(encoding="utf-8")))
def test_a_script_s_report_is_checked_as_gdm_experiment_s_before_any_work(name, files, tmp_path):
    """gdm-experiment's --report is checked (train.docsection.check_report); the scripts' were not: a
    config given as the report got a Markdown section in it, a binary file was a UnicodeDecodeError at the
    end of the work. Each refuses it at once, in one line, exit 2 (a new script: add it to SCRIPT_REPORTS)."""
    flag, args = SCRIPT_REPORTS[name]
    text = files["toml"].read_text()
    one_line_exit_2(script(name, *args, flag, str(files["toml"]), cwd=tmp_path),
                    f"{name}: error: invalid {flag} '{files['toml']}': expected a Markdown file ending in .md")
    assert files["toml"].read_text() == text and not (tmp_path / "o").exists()


def test_reward_criteria_refuses_a_config_a_text_file_or_a_binary_as_its_report(files, tmp_path):
    """It ran and inserted its section into a .toml (exit 0) or a .txt; a binary .md ended the run in a
    UnicodeDecodeError. Refused, the file as it was; a Markdown report is still written."""
    binary = tmp_path / "model.md"
    shutil.copy(files["onnx"], binary)
    notes = tmp_path / "notes.txt"
    notes.write_text("mine\n")
    run = ["--episodes", "1", "--gas", "neutral", "--lambdas", "0", "--report"]
    for report, needle in ((files["toml"], "expected a Markdown file ending in .md"),
                           (notes, "expected a Markdown file ending in .md"),
                           (binary, "model.md: is not UTF-8 text (it seems to be a gdm-export ONNX model); pass "
                                    "another --report")):
        before = report.read_bytes()
        one_line_exit_2(script("reward_criteria", *run, str(report), cwd=tmp_path), needle)
        assert report.read_bytes() == before
    p = script("reward_criteria", *run, str(files["md"]), cwd=tmp_path)
    assert p.returncode == 0 and "<!-- BEGIN reward-criteria" in files["md"].read_text(), p.stderr
