"""gdm-export and the torch-free policy runtime (issue 4)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from gdm_edge.env import EnvConfig
from gdm_edge.errors import InputFileError, ModelMismatchError
from gdm_edge.meta import ONNX_META_KEY
from gdm_edge.onnx_lite import content_digest
from gdm_edge.policy import PARITY_KEY, Policy
from export.exporter import drop_parity
from train.checkpoint import save_model
from train.qnet import QNet
from train.train_config import QNetConfig

SMALL = QNetConfig(conv1_channels=8, conv2_channels=8, hidden=(32,), padding=0)


def run_cli(module, *args, timeout=300):
    return subprocess.run([sys.executable, "-c", f"from {module} import cli; cli()", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    torch.manual_seed(0)
    net = QNet(16, SMALL)
    save_model(d / "model.pt", net, EnvConfig(), ["neutral"])
    p = run_cli("export.cli", str(d / "model.pt"), "--int8", "--json")
    assert p.returncode == 0, p.stderr
    return d, net, json.loads(p.stdout)


def test_export_json_and_parity(exported):
    d, _, out = exported
    assert out["onnx"] == str(d / "model.onnx") and out["bytes"] == (d / "model.onnx").stat().st_size
    assert out["parity"]["states"] >= 1000
    assert out["parity"]["max_abs_diff"] <= 1e-4 and out["parity"]["argmax_agreement"] == 1.0
    assert out["latency_us"]["p50"] > 0 and out["latency_us"]["p99"] >= out["latency_us"]["p50"]
    assert out["int8"]["argmax_agreement"] >= 0.99
    assert not list(d.glob("*.data")) and not list(d.glob("*.tmp"))  # self-contained


def test_export_into_a_folder_that_does_not_exist_yet(exported, tmp_path):
    d, _, _ = exported
    target = tmp_path / "new" / "deeper" / "m.onnx"
    p = run_cli("export.cli", str(d / "model.pt"), "-o", str(target), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["onnx"] == str(target) and target.is_file()
    assert "left from an earlier export" not in p.stderr  # no int8 model beside it: nothing to name


def test_onnx_file_structure_and_metadata_round_trip(exported):
    d, _, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    onnx.checker.check_model(m)
    assert [i.name for i in m.graph.input] == ["state"] and [o.name for o in m.graph.output] == ["q_values"]
    dims = m.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [x.dim_value for x in dims[1:]] == [3, 16, 16]
    ckpt = torch.load(d / "model.pt", weights_only=True)
    pol = Policy.load(d / "model.onnx", grid_size=16)
    meta = dict(pol.meta)
    assert meta.pop("package_version")
    expected = dict(ckpt["meta"])
    expected.pop("package_version")
    assert meta == json.loads(json.dumps(expected))
    assert pol.meta["action_names"] == ["UP", "DOWN", "LEFT", "RIGHT"]


def test_states_are_from_real_episodes_and_numpy_executor_matches(exported):
    from export.exporter import episode_states

    d, net, _ = exported
    states = episode_states(net, EnvConfig(), ["neutral"], 1000, seed=3)
    assert len(states) >= 1000
    # real observations: exactly one current cell, current ⊂ visited, concentrations only where visited
    assert np.all(states[:, 0].sum((1, 2)) == 1)
    assert np.all(states[:, 1][states[:, 0] == 1] == 1)
    assert np.all(states[:, 2][states[:, 1] == 0] == 0)
    ort_pol = Policy.load(d / "model.onnx")
    np_pol = Policy.load(d / "model.onnx", backend="numpy")
    assert ort_pol.backend == "onnxruntime" and np_pol.backend == "numpy"
    np.testing.assert_allclose(np_pol.q_values(states), ort_pol.q_values(states), atol=1e-5, rtol=0)
    with torch.no_grad():
        np.testing.assert_allclose(ort_pol.q_values(states), net(torch.from_numpy(states)).numpy(), atol=1e-4)


def test_act_masks_invalid_actions(exported):
    d, _, _ = exported
    pol = Policy.load(d / "model.onnx")
    x = np.zeros((3, 16, 16), np.float32)
    x[0, 0, 0] = x[1, 0, 0] = 1
    q = pol.q_values(x[None])[0]
    best = int(np.argmax(q))
    valid = np.ones(4, bool)
    valid[best] = False
    a = pol.act(x, valid)
    assert a != best and a == int(np.argmax(np.where(valid, q, -np.inf)))


@pytest.mark.parametrize("backend", ["onnxruntime", "numpy"])
def test_runtime_refuses_mismatches(exported, tmp_path, backend):
    d, _, _ = exported
    with pytest.raises(ModelMismatchError, match="grid_size"):
        Policy.load(d / "model.onnx", grid_size=12, backend=backend)
    m = onnx.load(str(d / "model.onnx"))
    del m.metadata_props[:]
    onnx.save(m, str(tmp_path / "nometa.onnx"))
    with pytest.raises(ModelMismatchError, match=ONNX_META_KEY):
        Policy.load(tmp_path / "nometa.onnx", backend=backend)
    pol = Policy.load(d / "model.onnx", backend=backend)
    with pytest.raises(ModelMismatchError, match="dtype"):
        pol.q_values(np.zeros((1, 3, 16, 16), np.float64))
    with pytest.raises(ModelMismatchError, match="shape"):
        pol.q_values(np.zeros((3, 16, 16), np.float32))
    with pytest.raises(InputFileError, match="a directory, not a model file"):  # it said "model file not found"
        Policy.load(tmp_path, backend=backend)
    with pytest.raises(InputFileError, match="model file not found"):
        Policy.load(tmp_path / "absent.onnx", backend=backend)


def _wrong_rank_model(path, exported_dir):
    """A valid gdm_edge ONNX model whose input is rank 2 (a flattened state)."""
    from gdm_edge.meta import make_meta, meta_to_json

    lin = torch.nn.Linear(768, 4)
    torch.onnx.export(lin, (torch.zeros(1, 768),), str(path), dynamo=False, input_names=["state"],
                      output_names=["q_values"], dynamic_axes={"state": {0: "N"}})
    m = onnx.load(str(path))
    e = m.metadata_props.add()
    e.key, e.value = ONNX_META_KEY, meta_to_json(make_meta(EnvConfig(), ["neutral"]))
    onnx.save(m, str(path))


def test_wrong_input_rank_refused_and_exit_2(exported, tmp_path):
    d, _, _ = exported
    _wrong_rank_model(tmp_path / "rank2.onnx", d)
    with pytest.raises(ModelMismatchError, match="rank"):
        Policy.load(tmp_path / "rank2.onnx")
    p = run_cli("train.eval_cli", "--policy", str(tmp_path / "rank2.onnx"), "--episodes", "2", "--no-progress")
    assert p.returncode == 2 and "rank" in p.stderr and "Traceback" not in p.stderr


def test_cli_refuses_other_grid_and_missing_key_with_exit_2(exported, tmp_path):
    d, _, _ = exported
    p = run_cli("train.eval_cli", "--policy", str(d / "model.onnx"), "--grid-size", "12", "--episodes", "2", "--no-progress")
    assert p.returncode == 2 and "grid" in p.stderr, p.stderr
    m = onnx.load(str(d / "model.onnx"))
    del m.metadata_props[:]
    onnx.save(m, str(tmp_path / "nometa.onnx"))
    p = run_cli("train.eval_cli", "--policy", str(tmp_path / "nometa.onnx"), "--episodes", "2", "--no-progress")
    assert p.returncode == 2 and ONNX_META_KEY in p.stderr


def _one_line_exit_2(p, needle):
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_bad_files_exit_2_one_line(exported, tmp_path):
    d, _, _ = exported
    raw = (d / "model.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    onx = (d / "model.onnx").read_bytes()
    (tmp_path / "cut.onnx").write_bytes(onx[: len(onx) // 3])  # not trunc.onnx: gdm-export trunc.pt's output
    (tmp_path / "junk.onnx").write_bytes(b"\x00garbage" * 100)
    # a file that is no zip (torch.save's format) says so, not torch's weights_only advice; an ONNX model too
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage" * 100)
    cases = [
        (("export.cli", str(tmp_path / "nope.pt")), "not found"),
        (("export.cli", str(tmp_path / "trunc.pt")), "trunc.pt"),
        (("export.cli", str(tmp_path / "other.pt")), "not a gdm-edge checkpoint"),
        (("train.eval_cli", "--policy", str(tmp_path / "cut.onnx"), "--episodes", "2"), "cut.onnx"),
        (("train.eval_cli", "--policy", str(tmp_path / "junk.onnx"), "--episodes", "2"), "junk.onnx"),
        (("export.cli", str(tmp_path / "junk.pt"), "-o", str(tmp_path / "j.onnx")), "junk.pt: not a torch checkpoint: not a zip archive"),
        (("train.eval_cli", "--policy", str(tmp_path / "junk.pt"), "--episodes", "2"), "not a zip archive"),
        (("export.cli", str(d / "model.onnx"), "-o", str(tmp_path / "m.onnx")), "(an ONNX model: gdm-export makes those from a model.pt)"),
        # the reverse: onnxruntime's "INVALID_PROTOBUF" said nothing of what to do
        (("gdm_edge.fly_cli", "--dry-run", "--model", str(d / "model.pt"), "--log", str(tmp_path / "f.jsonl")),
         "model.pt: a torch checkpoint, not an ONNX model: export it first (gdm-export "),
    ]
    # side by side: each is a process importing torch (about 3 s), and they are independent
    procs = [subprocess.Popen([sys.executable, "-c", f"from {args[0]} import cli; cli()", *args[1:]],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for args, _ in cases]
    for proc, (args, needle) in zip(procs, cases):
        out, err = proc.communicate(timeout=300)
        p = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
        _one_line_exit_2(p, needle)
        assert "weights_only" not in p.stderr, args
    with pytest.raises(InputFileError):
        Policy.load(tmp_path / "cut.onnx", backend="numpy")


def test_runtime_never_imports_torch(exported):
    d, _, _ = exported
    code = textwrap.dedent(f"""
        import sys
        import numpy as np
        from gdm_edge.env import EnvConfig, GDMEnv
        from gdm_edge.policy import Policy
        pol = Policy.load({str(d / 'model.onnx')!r}, grid_size=16)
        env = GDMEnv(EnvConfig(budget=100), "neutral", seed=0)
        obs = env.reset()
        for _ in range(100):
            obs, _, done, _ = env.step(pol.act(obs, env.valid_actions()))
        assert 'torch' not in sys.modules, 'torch was imported'
        print('decisions', env.steps)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "decisions 100" in p.stdout


def test_eval_of_onnx_and_pt_give_identical_metrics(exported):
    d, _, _ = exported
    outs = []
    for model in ("model.pt", "model.onnx"):
        p = run_cli("train.eval_cli", "--policy", str(d / model), "--gas", "all", "--episodes", "60", "--seed", "4",
                    "--json", "--no-progress")
        assert p.returncode == 0, p.stderr
        outs.append(json.loads(p.stdout)["metrics"])
    assert outs[0] == outs[1]
    assert outs[0]["mse"]["std"] > 0  # a real spread of episodes (different plumes), not one number repeated


# -- the output is installed only once proven; a bad model is refused before it flies ----------


def _staging_left(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_sigterm_or_sighup_ends_an_export_as_a_ctrl_c_does(exported, tmp_path, sig):
    """gdm-demo passes a stop on to its export step as the signal it got, and a service manager sends
    SIGTERM: either killed gdm-export, leaving its staging folder beside the output."""
    d, _, _ = exported
    out = tmp_path / "m.onnx"
    p = subprocess.Popen([sys.executable, "-c", "from export.cli import cli; cli()", str(d / "model.pt"), "-o",
                          str(out), "--states", "200000"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not _staging_left(tmp_path) and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _staging_left(tmp_path), "the export never staged"
        p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130 and err.strip().endswith("gdm-export: interrupted"), (p.returncode, err[-800:])
    assert _staging_left(tmp_path) == [] and not out.exists()


def test_export_refuses_an_existing_output_and_replaces_it_only_with_overwrite(exported, tmp_path):
    d, net, _ = exported
    keep = tmp_path / "keep.onnx"  # no gdm-export model: kept even with --overwrite
    keep.write_bytes(b"precious")
    for extra in ((), ("--overwrite",)):
        _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "-o", str(keep), *extra),
                         "keep.onnx: exists and is not a gdm-export ONNX model (it seems to be a text file beginning "
                         "'precious'): --overwrite replaces only a gdm-export ONNX model; pass another --output")
    assert keep.read_bytes() == b"precious"
    out = tmp_path / "old.onnx"  # an earlier export: refused, then replaced with --overwrite
    shutil.copy(d / "model.onnx", out)
    _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "-o", str(out)),
                     "exists (a gdm-export ONNX model); pass another --output, or --overwrite")
    (tmp_path / "q.int8.onnx").write_bytes(b"int8")  # the int8 output is checked before anything is done too
    _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "-o", str(tmp_path / "q.onnx"), "--int8"), "q.int8.onnx")
    assert not (tmp_path / "q.onnx").exists()
    p = run_cli("export.cli", str(d / "model.pt"), "-o", str(out), "--overwrite", "--json")
    assert p.returncode == 0, p.stderr
    pol = Policy.load(out, grid_size=16)
    rec = json.loads(p.stdout)["parity"]
    # the proof is in the file: the same figures gdm-export printed, its tolerance and its source
    # and the digest of the file it proves
    assert pol.parity == dict(rec, tolerance=1e-4, seed=0, source="model.pt",
                              sha256=content_digest(out.read_bytes(), PARITY_KEY))
    assert _staging_left(tmp_path) == []
    log = tmp_path / "f.jsonl"  # and gdm-fly keeps it with the flight
    p = run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(out), "--log", str(log), "--budget", "2")
    assert p.returncode == 0, p.stderr
    assert json.loads(log.read_text().splitlines()[0])["model_parity"] == pol.parity


@pytest.mark.parametrize("fail_at", ["proof", "interrupt", "int8"])
def test_a_failed_or_interrupted_export_leaves_the_earlier_model_as_it_was(exported, tmp_path, monkeypatch, fail_at):
    import export.cli as ecli
    import export.exporter as ex

    d, _, _ = exported
    out, q_out = tmp_path / "m.onnx", tmp_path / "m.int8.onnx"
    assert ecli.main([str(d / "model.pt"), "-o", str(out), "--int8", "--min-agreement", "0", "--json"]) == 0
    before, q_before, inode = out.read_bytes(), q_out.read_bytes(), out.stat().st_ino
    argv = [str(d / "model.pt"), "-o", str(out), "--overwrite", "--int8", "--json"]
    real, calls = ex.parity, []

    def parity(net, pol, states):  # the fp32 proof, then the int8 one
        calls.append(pol.path.name)
        if fail_at == "interrupt":  # Ctrl-C once the file is exported, before it is proven
            raise KeyboardInterrupt
        p = real(net, pol, states)
        return ex.Parity(p.states, p.max_abs_diff, 0.5) if fail_at == "int8" and len(calls) == 2 else p

    monkeypatch.setattr(ex, "parity", parity)
    if fail_at == "proof":  # any fp32 difference beyond the tolerance
        monkeypatch.setattr(ecli, "MAX_ABS_DIFF", -1.0)
    with pytest.raises(KeyboardInterrupt if fail_at == "interrupt" else ecli.ParityError,
                       match={"interrupt": None, "proof": "nothing written", "int8": "not written"}[fail_at]):
        ecli.main(argv)
    # (the export is deterministic: a new fp32 file has the old bytes, so the inode tells them apart)
    if fail_at == "int8":  # the new fp32 model is proven and installed; the refused int8 one is not
        assert out.stat().st_ino != inode and Policy.load(out).parity["argmax_agreement"] == 1.0
        assert not q_out.exists()  # the earlier int8 model was the replaced fp32 model's
    else:
        assert out.stat().st_ino == inode and out.read_bytes() == before
        assert q_out.read_bytes() == q_before
    assert _staging_left(tmp_path) == []


@pytest.mark.parametrize("int8", [True, False])
def test_overwrite_never_leaves_the_replaced_model_s_int8_beside_the_new_one(exported, tmp_path, monkeypatch, caplog,
                                                                           int8):
    """A failed --int8 --overwrite of another model left the earlier run's .int8.onnx beside the new fp32
    model: the quantisation of a model no longer there, taken for this one's. So did an export without
    --int8 (with a warning). It is removed, and the command says so."""
    import logging

    import export.cli as ecli
    import export.exporter as ex

    d, _, _ = exported
    out, q_out = tmp_path / "m.onnx", tmp_path / "m.int8.onnx"
    assert ecli.main([str(d / "model.pt"), "-o", str(out), "--int8", "--min-agreement", "0", "--json"]) == 0
    torch.manual_seed(1)
    save_model(tmp_path / "other.pt", QNet(16, SMALL), EnvConfig(), ["neutral"])
    real, calls = ex.parity, []

    def parity(net, pol, states):  # the fp32 proof passes, the int8 one fails
        calls.append(pol.path.name)
        p = real(net, pol, states)
        return ex.Parity(p.states, p.max_abs_diff, 0.5) if len(calls) == 2 else p

    monkeypatch.setattr(ex, "parity", parity)
    caplog.set_level(logging.INFO, logger="gdm-export")
    argv = [str(tmp_path / "other.pt"), "-o", str(out), "--overwrite", "--json"]
    if int8:
        with pytest.raises(ecli.ParityError, match="int8 model not written"):
            ecli.main([*argv, "--int8"])
    else:
        assert ecli.main(argv) == 0
    assert Policy.load(out).parity["source"] == "other.pt"  # the new fp32 model is installed
    assert not q_out.exists()
    assert (f"{q_out}, the replaced model's int8 version, is removed" if int8 else f"removed {q_out}") in caplog.text
    assert _staging_left(tmp_path) == []


def test_a_stop_just_after_the_staging_folder_is_made_removes_it(exported, tmp_path, monkeypatch):
    """The SIGTERM test above, sent as soon as the folder shows, once left it: the stop came inside
    tempfile.mkdtemp, after its mkdir and before the name it returned reached the block that removes it."""
    import export.cli as ecli

    d, _, _ = exported
    out, real = tmp_path / "m.onnx", os.mkdir

    def mkdir(path, *a, **kw):
        real(path, *a, **kw)
        if Path(path).name.startswith(".m.onnx."):
            raise KeyboardInterrupt("SIGTERM")  # the stop, just after the syscall

    monkeypatch.setattr(os, "mkdir", mkdir)
    with pytest.raises(KeyboardInterrupt):
        ecli.main([str(d / "model.pt"), "-o", str(out), "--json"])
    assert _staging_left(tmp_path) == [] and not out.exists()


def test_a_sigterm_whose_keyboardinterrupt_is_swallowed_still_ends_the_export(exported, tmp_path, monkeypatch):
    """The SIGTERM test above failed one run in four beside another busy process: the export finished
    and exited 0 (a C extension that checks for signals ran the handler and cleared its exception).
    Each stage now asks whether a stop came: the output is not written, the staging folder goes."""
    import export.cli as ecli
    import export.exporter as ex

    d, _, _ = exported
    real = ex.episode_states

    def episode_states(*a, **kw):
        states = real(*a, **kw)
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        except KeyboardInterrupt:
            pass  # swallowed
        return states

    monkeypatch.setattr(ex, "episode_states", episode_states)
    out = tmp_path / "m.onnx"
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        ecli.main([str(d / "model.pt"), "-o", str(out), "--json"])
    assert not out.exists() and _staging_left(tmp_path) == []


def test_a_mismatch_of_the_int8_model_names_the_int8_file_not_the_source(exported, tmp_path, monkeypatch):
    """Every mismatch in the staging folder was named as the source checkpoint's: the quantised model's too,
    though model.pt was fine and its fp32 model installed."""
    import export.cli as ecli
    from gdm_edge.errors import ModelMismatchError

    d, _, _ = exported
    out = tmp_path / "m.onnx"
    real = Policy.load

    def load(path, *a, **kw):
        if Path(path).name.startswith("int8"):
            raise ModelMismatchError("grid_size", 16, 8, path)
        return real(path, *a, **kw)

    monkeypatch.setattr(Policy, "load", staticmethod(load))
    with pytest.raises(ModelMismatchError) as e:
        ecli.main([str(d / "model.pt"), "-o", str(out), "--int8", "--json"])
    assert e.value.path == tmp_path / "m.int8.onnx" and str(e.value).startswith(f"{tmp_path / 'm.int8.onnx'}: "), e.value
    assert Policy.load(out).parity["source"] == "model.pt"  # the fp32 model, installed
    with pytest.raises(ModelMismatchError) as e:  # a mismatch of the fp32 model is still the source's
        monkeypatch.setattr(Policy, "load", staticmethod(lambda path, *a, **kw: (_ for _ in ()).throw(
            ModelMismatchError("grid_size", 16, 8, path))))
        ecli.main([str(d / "model.pt"), "-o", str(tmp_path / "n.onnx"), "--json"])
    assert e.value.path == d / "model.pt", e.value


def test_nan_weights_are_refused_by_the_exporter_and_by_the_runtime(exported, tmp_path):
    d, _, _ = exported
    ckpt = torch.load(d / "model.pt", weights_only=True)
    ckpt["state_dict"]["net.7.bias"] = torch.full_like(ckpt["state_dict"]["net.7.bias"], float("nan"))
    torch.save(ckpt, tmp_path / "nan.pt")
    _one_line_exit_2(run_cli("export.cli", str(tmp_path / "nan.pt"), "-o", str(tmp_path / "nan.onnx")), "NaN")
    assert not (tmp_path / "nan.onnx").exists()
    _one_line_exit_2(run_cli("train.eval_cli", "--policy", str(tmp_path / "nan.pt"), "--episodes", "2"), "NaN")
    # an ONNX file whose weights went bad after export (before this check existed, it flew: argmax of NaNs)
    m = onnx.load(str(d / "model.onnx"))
    init = next(t for t in m.graph.initializer if t.dims == [4])
    arr = onnx.numpy_helper.to_array(init).copy()
    arr[2] = np.inf
    init.CopyFrom(onnx.numpy_helper.from_array(arr, init.name))
    onnx.save(m, str(tmp_path / "proven.onnx"))  # its parity proof's digest no longer matches: refused as that
    with pytest.raises(ModelMismatchError, match="contents"):
        Policy.load(tmp_path / "proven.onnx")
    drop_parity(m)  # without a proof, the blank state's NaN Q-values refuse it
    onnx.save(m, str(tmp_path / "inf.onnx"))
    for backend in ("onnxruntime", "numpy"):
        with pytest.raises(ModelMismatchError, match="weights"):
            Policy.load(tmp_path / "inf.onnx", backend=backend)
    log = tmp_path / "f.jsonl"
    p = run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tmp_path / "inf.onnx"), "--log", str(log))
    _one_line_exit_2(p, "weights")
    assert not log.exists()


def _flip_weight_bit(src, dst, index=20):
    """``src`` with one exponent bit of one weight flipped in the file's bytes, as a bad copy would."""
    m = onnx.load(str(src))
    init = max(m.graph.initializer, key=lambda t: len(t.raw_data))
    raw = bytearray(init.raw_data)
    raw[4 * index + 3] ^= 0x20
    data = bytearray(src.read_bytes())
    at = data.find(bytes(init.raw_data))
    assert at > 0 and data.find(bytes(init.raw_data), at + 1) == -1
    data[at : at + len(raw)] = raw
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("backend", ["onnxruntime", "numpy"])
def test_one_flipped_bit_in_a_weight_is_refused_by_the_parity_proof_s_digest(exported, tmp_path, backend):
    """The parity proof stores a digest of the file it proves: a copy with one bit flipped in one weight
    still loads, gives finite Q-values and (before the digest) flew another policy under the old proof."""
    d, _, _ = exported
    pol = Policy.load(d / "model.onnx", backend=backend)
    assert len(pol.parity["sha256"]) == 64
    bad = _flip_weight_bit(d / "model.onnx", tmp_path / "flip.onnx")
    m = onnx.load(str(bad))
    drop_parity(m)
    onnx.save(m, str(tmp_path / "unproven.onnx"))
    x = np.random.default_rng(0).random((64, 3, 16, 16), dtype=np.float32)
    changed = Policy.load(tmp_path / "unproven.onnx", backend=backend)  # what the digest guards against
    assert not np.allclose(changed.q_values(x), pol.q_values(x), atol=1e-4)
    with pytest.raises(ModelMismatchError, match="contents"):
        Policy.load(bad, backend=backend)
    # the int8 model's proof is of its own file
    q = Policy.load(d / "model.int8.onnx")
    assert q.parity["sha256"] != pol.parity["sha256"]
    if backend == "onnxruntime":
        log = tmp_path / "f.jsonl"
        _one_line_exit_2(run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(bad), "--log", str(log)),
                         "changed since its export")
        assert not log.exists()
        p = run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tmp_path / "unproven.onnx"),
                    "--log", str(tmp_path / "g.jsonl"), "--budget", "3")
        assert p.returncode == 0 and "carries no parity proof" in p.stderr, p.stderr


def test_the_numpy_executor_refuses_a_graph_it_would_run_wrongly_or_crash_on(exported, tmp_path):
    """Under the numpy fallback a node reading a name nothing defines was a KeyError traceback at load
    (onnxruntime refuses it cleanly), an int8 model was 'not a readable ONNX model', and a Conv's
    string auto_pad was silently ignored (an unpadded convolution)."""
    d, _, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    drop_parity(m)
    m.graph.node[-1].input[0] = "nowhere"
    onnx.save(m, str(tmp_path / "dangling.onnx"))
    with pytest.raises(ModelMismatchError, match="'nowhere', which no earlier node"):
        Policy.load(tmp_path / "dangling.onnx", backend="numpy")
    with pytest.raises(ModelMismatchError, match="int8 model needs onnxruntime"):
        Policy.load(d / "model.int8.onnx", backend="numpy")
    m = onnx.load(str(d / "model.onnx"))
    drop_parity(m)
    conv = next(n for n in m.graph.node if n.op_type == "Conv")
    del conv.attribute[:]
    conv.attribute.append(onnx.helper.make_attribute("auto_pad", "SAME_UPPER"))
    onnx.save(m, str(tmp_path / "autopad.onnx"))
    with pytest.raises(ModelMismatchError, match="auto_pad SAME_UPPER"):
        Policy.load(tmp_path / "autopad.onnx", backend="numpy")


def test_a_training_folder_given_as_the_model_is_named_as_one(exported):
    d, _, _ = exported  # it was "file not found"
    _one_line_exit_2(run_cli("export.cli", str(d)), "is a folder, not a checkpoint file (a gdm-train --out folder? "
                                                   "name its model.pt)")


def test_a_stale_int8_model_beside_a_new_export_is_named(exported, tmp_path):
    d, _, _ = exported
    (tmp_path / "m.int8.onnx").write_bytes((d / "model.int8.onnx").read_bytes())  # an earlier export's
    p = run_cli("export.cli", str(d / "model.pt"), "-o", str(tmp_path / "m.onnx"))
    assert p.returncode == 0 and "m.int8.onnx is left from an earlier export" in p.stderr, p.stderr


def test_parity_states_are_bounded_and_collected_in_batches(exported, monkeypatch):
    """--states 10^7 was accepted and ended in an out-of-memory kill: it is refused over 200000, and the
    states come from batches of episodes, the same as one batch gives for the default count."""
    import export.exporter as ex

    d, net, _ = exported
    _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "--states", "10000000"), "1000..200000")
    monkeypatch.setattr(ex, "EPISODES_PER_BATCH", 1000)
    one = ex.episode_states(net, EnvConfig(budget=9), ["neutral"], 1000, 3)
    monkeypatch.setattr(ex, "EPISODES_PER_BATCH", 4)
    batched = ex.episode_states(net, EnvConfig(budget=9), ["neutral"], 1000, 3)
    assert one.shape == batched.shape == (100 * 10, 3, 16, 16)
    # episode k is the same plume in both; its first state (the start cell on an empty map) is equal
    np.testing.assert_array_equal(one[:100], batched.reshape(25, 10, 4, 3, 16, 16)[:, 0].reshape(100, 3, 16, 16))


@pytest.mark.parametrize("field, value", [("action_names", 5), ("channels", None), ("start_cell", 5),
                                          ("start_cell", [0, 16]), ("budget", "x"), ("budget", 0),
                                          ("obstacle", "false"), ("gases", "neutral"), ("gases", ["Z"]),
                                          ("gases", []), ("env", "x")])
def test_a_malformed_metadata_field_is_one_line_not_a_traceback(exported, tmp_path, field, value):
    d, _, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    prop = next(p for p in m.metadata_props if p.key == ONNX_META_KEY)
    meta = json.loads(prop.value)
    meta[field] = value
    prop.value = json.dumps(meta)
    drop_parity(m)
    onnx.save(m, str(tmp_path / "bad.onnx"))
    for backend in ("onnxruntime", "numpy"):
        with pytest.raises(ModelMismatchError, match=field):
            Policy.load(tmp_path / "bad.onnx", backend=backend)
    if (field, value) in (("start_cell", 5), ("obstacle", "false")):  # a TypeError; True for bool("false")
        _one_line_exit_2(run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tmp_path / "bad.onnx"),
                                 "--log", str(tmp_path / "f.jsonl")), field)


@pytest.mark.parametrize("field, value", [("conc_scale", 1.0), ("budget", 30), ("start_cell", [1, 0]),
                                          ("obstacle", True), ("grid_size", 12)])
def test_the_metadata_s_environment_must_agree_with_its_top_level_copy(exported, tmp_path, field, value):
    """gdm-fly reads the top-level fields, gdm-eval the ``env`` copy: with env.conc_scale 1 and the
    top-level 8, gdm-eval scored the model on observations gdm-fly would never give it, exit 0."""
    d, _, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    prop = next(p for p in m.metadata_props if p.key == ONNX_META_KEY)
    meta = json.loads(prop.value)
    meta["env"][field] = value
    prop.value = json.dumps(meta)
    drop_parity(m)
    onnx.save(m, str(tmp_path / "two.onnx"))
    from train.checkpoint import load_model
    from train.eval_cli import main as eval_main

    with pytest.raises(ModelMismatchError, match=f"env.{field}"):
        Policy.load(tmp_path / "two.onnx")
    with pytest.raises(ModelMismatchError, match=f"env.{field}"):
        eval_main(["--policy", str(tmp_path / "two.onnx"), "--episodes", "2"])
    ckpt = torch.load(d / "model.pt", weights_only=True)
    ckpt["config"]["env"][field] = value
    torch.save(ckpt, tmp_path / "two.pt")
    with pytest.raises(ModelMismatchError, match=f"config.env.{field}"):
        load_model(tmp_path / "two.pt")
    if field == "conc_scale":  # gdm-eval scored the model at 1.0 (MSE 1.33 against 0.91), exit 0
        _one_line_exit_2(run_cli("train.eval_cli", "--policy", str(tmp_path / "two.onnx"), "--episodes", "2"),
                         "env.conc_scale")


def test_a_mismatch_names_the_model_file(exported, tmp_path):
    """"model grid_size mismatch: runtime expects 8, model has 16" did not say which model: a user with
    several could not tell which one was wrong. Each site names it: the metadata's checks (which do not know
    the file) through their loaders, the runtime's own, and gdm-eval's --config against the model."""
    from train.policies import load_policy
    from train.eval_cli import build_parser

    d, _, _ = exported
    onnx_path, pt_path = tmp_path / "second.onnx", tmp_path / "second.pt"
    shutil.copy(d / "model.onnx", onnx_path)
    _one_line_exit_2(run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(onnx_path), "--grid-size", "8",
                             "--log", str(tmp_path / "f.jsonl")),
                     f"gdm-fly: error: {onnx_path}: model grid_size mismatch: runtime expects 8, model has 16")
    ckpt = torch.load(d / "model.pt", weights_only=True)
    ckpt["config"]["env"]["budget"] = 30  # its config.env says otherwise than its meta
    torch.save(ckpt, pt_path)
    _one_line_exit_2(run_cli("train.eval_cli", "--policy", str(pt_path), "--episodes", "2"),
                     f"gdm-eval: error: {pt_path}: model config.env.budget mismatch")
    pol = Policy.load(onnx_path)
    with pytest.raises(ModelMismatchError, match="dtype") as e:  # at run time, after the load
        pol.q_values(np.zeros((1, 3, 16, 16), np.float64))
    assert str(e.value).startswith(f"{onnx_path}: ") and e.value.path == onnx_path
    (tmp_path / "cs.toml").write_text("[env]\nconc_scale = 0.5\n")
    args = build_parser().parse_args(["--policy", str(onnx_path), "--config", str(tmp_path / "cs.toml")])
    with pytest.raises(ModelMismatchError, match="conc_scale") as e:
        load_policy(args.policy, args)
    assert str(e.value).startswith(f"{onnx_path}: ")


@pytest.mark.parametrize("value", ["eight", 0.0, -8.0, float("nan"), True])
def test_a_bad_conc_scale_in_the_metadata_is_refused_at_load(exported, tmp_path, value):
    d, _, _ = exported
    m = onnx.load(str(d / "model.onnx"))
    prop = next(p for p in m.metadata_props if p.key == ONNX_META_KEY)
    meta = json.loads(prop.value)
    meta["conc_scale"] = value
    prop.value = json.dumps(meta)  # NaN is written as the NaN literal Python's json reads back
    onnx.save(m, str(tmp_path / "bad.onnx"))
    for backend in ("onnxruntime", "numpy"):
        with pytest.raises(ModelMismatchError, match="conc_scale"):
            Policy.load(tmp_path / "bad.onnx", backend=backend)
    _one_line_exit_2(run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tmp_path / "bad.onnx"),
                             "--log", str(tmp_path / "f.jsonl")), "conc_scale")


def test_the_installed_file_s_check_runs_in_parity_s_chunks_with_the_same_result(exported, tmp_path):
    """gdm-export checked the file it installs (``_proven``) on every parity state at once, in two sessions:
    about 35 KB a state, 1.07 GB at --states 20000. It now computes them ``in_chunks``, as ``parity`` does:
    the same Q-values and the same verdict whatever the chunk."""
    from export.cli import ParityError, _proven
    from export.exporter import episode_states, export_onnx, in_chunks, parity, with_parity
    from gdm_edge.meta import make_meta

    d, net, _ = exported
    env = EnvConfig(budget=9)
    states = episode_states(net, env, ["neutral"], 1000, 3)
    raw = export_onnx(net, make_meta(env, ["neutral"]), tmp_path / "raw.onnx")
    pol = _proven(with_parity(raw, tmp_path / "m.onnx", {"states": len(states)}), raw, states, 16, chunk=7)
    whole = pol.q_values(states)
    assert np.array_equal(in_chunks(pol.q_values, states, 7), whole)
    assert parity(net, pol, states, chunk=7) == parity(net, pol, states, chunk=len(states))
    torch.manual_seed(1)  # a file that is not the one proven: refused, chunk by chunk too
    other = export_onnx(QNet(16, SMALL), make_meta(env, ["neutral"]), tmp_path / "other.onnx")
    with pytest.raises(ParityError, match="Q-values changed"):
        _proven(with_parity(other, tmp_path / "o.onnx", {"states": len(states)}), raw, states, 16, chunk=7)


def test_gdm_export_says_each_stage_as_it_starts(exported, tmp_path, caplog):
    """--states 200000 ran a minute with nothing on stderr: a line per stage now (collecting, parity, int8)."""
    import logging

    import export.cli as ecli

    d, _, _ = exported
    with caplog.at_level(logging.INFO, logger="gdm-export"):
        assert ecli.main([str(d / "model.pt"), "-o", str(tmp_path / "s.onnx"), "--int8", "--json"]) == 0
    said = [r.getMessage() for r in caplog.records if r.name == "gdm-export"]
    assert said == ["collecting 1000 parity states from 14 episodes of the model's environment",
                    "parity: onnxruntime against torch on 1092 states",
                    "int8: quantising, then its argmax agreement on 1092 states"], said


@pytest.mark.parametrize("args, needle", [(["--opset", "6"], "--opset"), (["--opset", "99"], "7..")])
def test_export_bad_opset_or_output_is_one_line_exit_2(exported, tmp_path, args, needle):
    d, _, _ = exported
    _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "-o", str(tmp_path / "o.onnx"), *args), needle)
    assert list(tmp_path.iterdir()) == []


def test_export_into_a_folder_named_like_a_model_is_one_line_exit_2(exported, tmp_path):
    d, _, _ = exported
    (tmp_path / "dir.onnx").mkdir()
    _one_line_exit_2(run_cli("export.cli", str(d / "model.pt"), "-o", str(tmp_path / "dir.onnx")), "folder")


def test_gdm_fly_flies_the_model_s_obstacle_layout_and_names_what_differs_from_training(tmp_path):
    """A model trained with the block at another place: --obstacle declares that layout, not the
    default one; flown without --obstacle, from another start cell or for more moves than it was
    trained for, gdm-fly says so (a warning each: the policy acts, on states it never saw)."""
    from export.exporter import export_onnx
    from gdm_edge.meta import make_meta

    torch.manual_seed(0)
    cfg = EnvConfig(obstacle=True, obstacle_cell=(2, 3), obstacle_shape=(2, 4))
    export_onnx(QNet(16, SMALL), make_meta(cfg, ["neutral"]), tmp_path / "m.onnx")

    def dry(*extra):
        log = tmp_path / "f.jsonl"
        p = run_cli("gdm_edge.fly_cli", "--dry-run", "--model", str(tmp_path / "m.onnx"), "--log", str(log),
                    "--overwrite", "--budget", "20", *extra)
        assert p.returncode == 0, p.stderr
        header, *rest = [json.loads(ln) for ln in log.read_text().splitlines()]
        steps = [r for r in rest if r["kind"] == "step"]
        return p.stderr, header, {tuple(s["cell"]) for s in steps}

    block = {(r, c) for r in (2, 3) for c in (3, 4, 5, 6)}
    err, header, cells = dry("--obstacle")
    assert {tuple(c) for c in header["obstacle_cells"]} == block and not cells & block
    assert "trained" not in err
    err, header, _ = dry("--start-cell", "5,5", "--budget", "90")
    assert header["obstacle_cells"] == []
    assert "trained with an obstacle block (2x4 at row 2, col 3)" in err
    assert "trained from start cell (0, 0)" in err and "trained for 77 moves" in err
