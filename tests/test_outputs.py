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
