"""train.model_file: model.pt's config and meta read without torch, equal to what torch reads."""

import subprocess
import sys
import zipfile

import pytest
import torch

from gdm_edge.cli import MissingExtra, require_extra
from train.checkpoint import load_checkpoint
from train.model_file import NotPlain, read_model_config


def test_reads_what_torch_reads_from_a_trained_model_and_its_snapshots(snapshot_run):
    files = [snapshot_run / "model.pt", *sorted((snapshot_run / "snapshots").glob("*.pt"))]
    assert len(files) == 3
    for p in files:
        ckpt = load_checkpoint(p)
        config, meta = read_model_config(p)
        assert config == ckpt["config"] and meta == ckpt["meta"]
        assert config["train"]["gas"] == "all" and ("selected" in config or "validation" in config)
    # the snapshots differ in what they record, so equality above is not of one constant
    assert read_model_config(files[1])[0] != read_model_config(files[2])[0]


def test_reading_imports_no_torch(snapshot_run):
    code = ("import sys; from train.model_file import read_model_config; "
            f"c, m = read_model_config({str(snapshot_run / 'model.pt')!r}); "
            "print(sorted(c)[:2], 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "False"


def test_anything_else_is_left_to_torch(snapshot_run, tmp_path):
    """Not a zip, a torn zip, a pickle naming other classes, a checkpoint of another shape, a meta of
    another format: NotPlain, never a guess (the caller then asks load_checkpoint)."""
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip at all")
    torn = tmp_path / "torn.pt"
    torn.write_bytes((snapshot_run / "model.pt").read_bytes()[:2000])
    other = tmp_path / "other.pt"
    ckpt = load_checkpoint(snapshot_run / "model.pt")
    torch.save({**ckpt, "config": {**ckpt["config"], "extra": torch.Size([3])}}, other)  # a torch class in config
    shape = tmp_path / "shape.pt"
    torch.save({"state_dict": ckpt["state_dict"], "config": ckpt["config"]}, shape)  # no meta
    fmt = tmp_path / "fmt.pt"
    torch.save({**ckpt, "meta": {**ckpt["meta"], "format_version": 999}}, fmt)
    for p in (junk, torn, other, shape, fmt):
        with pytest.raises(NotPlain):
            read_model_config(p)
    assert zipfile.is_zipfile(other)  # it was a real torch file, refused for what it names


def test_require_extra_finds_modules_without_importing_them():
    require_extra("train", "json", "matplotlib")  # installed here: no error
    with pytest.raises(MissingExtra, match=r"no_such_module_xyz.*pip install 'gdm-edge\[train\]'"):
        require_extra("train", "json", "no_such_module_xyz")
    with pytest.raises(MissingExtra):
        require_extra("dist", "no_such_pkg_xyz.sub")  # its parent is missing
    code = "import sys; from gdm_edge.cli import require_extra; require_extra('train', 'matplotlib'); " \
           "print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr
