"""``gdm-export MODEL.pt [-o MODEL.onnx] [--int8] [--opset N]``: ONNX with metadata and a parity proof."""

from __future__ import annotations

import logging
import os
import secrets
import shutil
from pathlib import Path

import numpy as np

from gdm_edge.cli import (STOP_SIGNALS, ArgumentParser, check_seed, check_suffix, emit, entry, file_head,
                          raise_if_stopped, refuse_an_input_as_output, refuse_to_replace, require_extra,
                          signals_interrupt)
from gdm_edge.errors import ConfigError, GdmError, InputFileError, ModelMismatchError

log = logging.getLogger("gdm-export")

MAX_ABS_DIFF, MIN_FP32_AGREEMENT = 1e-4, 1.0
MAX_STATES = 200_000
"""The most parity states: 600 MB of observations (3 KB each for a 16x16 grid); 10^7, the old limit,
would have needed 30 GB and ended in the kernel's OOM kill rather than an error."""


class ParityError(GdmError):
    pass


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-export", description=__doc__)
    p.add_argument("model", help="model.pt written by gdm-train")
    p.add_argument("-o", "--output", help="output .onnx (default: beside the model)")
    p.add_argument("--int8", action="store_true", help="also write a dynamically quantised MODEL.int8.onnx")
    p.add_argument("--min-agreement", type=float, default=0.99, help="int8: least argmax agreement to write it (default 0.99)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--states", type=int, default=1000, help="parity states from real episodes (>= 1000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing output (.onnx, .int8.onnx), if it is a gdm-export model (any other file "
                        "is refused)")
    p.add_argument("--json", action="store_true")
    return p


def human(r: dict) -> str:
    p = r["parity"]
    s = (f"wrote {r['onnx']} ({r['bytes']} bytes)\n"
         f"parity vs torch on {p['states']} states from real episodes: max |dQ| = {p['max_abs_diff']:.2e}, "
         f"argmax agreement {100 * p['argmax_agreement']:.2f} %\n"
         f"latency (1 thread, batch 1): p50 {r['latency_us']['p50']:.1f} us, p99 {r['latency_us']['p99']:.1f} us")
    if "int8" in r:
        q = r["int8"]
        s += (f"\nint8: {q['onnx']} ({q['bytes']} bytes), argmax agreement {100 * q['argmax_agreement']:.2f} %, "
              f"p50 {q['latency_us']['p50']:.1f} us")
    return s


def is_exported_model(path: Path) -> bool:
    """Whether ``path`` is an ONNX model carrying gdm-edge's metadata (what gdm-export writes): the only
    file --overwrite replaces."""
    from gdm_edge.meta import ONNX_META_KEY
    from gdm_edge.onnx_lite import read_onnx

    if file_head(path, 1) != b"\x08":  # ModelProto's first field, ir_version: no need to read a large file whole
        return False
    try:
        return ONNX_META_KEY in read_onnx(path).metadata
    except (InputFileError, OSError):
        return False


def _output(path: Path, overwrite: bool) -> Path:
    if path.is_dir():
        raise InputFileError(path, "is a folder; give a file name ending in .onnx")
    if path.exists() and not path.is_file():  # a pipe, a device: the atomic rename would replace it
        raise InputFileError(path, "not a regular file; give a file name ending in .onnx")
    if path.is_file() and path.stat().st_size > 0:  # an empty file holds nothing: used
        refuse_to_replace(path, "--output", overwrite, "a gdm-export ONNX model", is_exported_model)
    return path


def main(argv: list[str] | None = None) -> int:
    # a SIGTERM (gdm-demo passing a stop on, a service manager) or SIGHUP ends it as a Ctrl-C does: the
    # staging folder removed, the output as it was; they killed it and left the folder
    with signals_interrupt(*STOP_SIGNALS):
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    require_extra("train", "torch", "onnx")
    if not 1000 <= args.states <= MAX_STATES:
        raise ConfigError("--states", args.states, f"an integer in 1000..{MAX_STATES}")
    check_seed("--seed", args.seed)
    if not 0.0 <= args.min_agreement <= 1.0:
        raise ConfigError("--min-agreement", args.min_agreement, "a fraction in [0, 1]")
    src = Path(args.model)
    out = Path(args.output) if args.output else src.with_suffix(".onnx")
    q_out = out.with_name(out.stem + ".int8.onnx")
    refuse_an_input_as_output([("--output", out), ("--output", q_out if args.int8 else None)], [("MODEL", src)])
    check_suffix("--output", out, [".onnx"])
    _output(out, args.overwrite)  # these before torch's import: a refused output is said at once
    if args.int8:
        _output(q_out, args.overwrite)
    from export.exporter import episode_states, export_onnx, latency_us, opset_range, parity, state_episodes, with_parity
    from gdm_edge.policy import Policy
    from train.checkpoint import load_model

    lo, hi = opset_range()
    if not lo <= args.opset <= hi:
        raise ConfigError("--opset", args.opset, f"an ONNX opset torch's exporter writes, {lo}..{hi}")
    net, env_config, ckpt = load_model(src)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)  # -o into a folder that does not exist yet
    except OSError as e:
        raise InputFileError(out, f"cannot write there ({e.strerror or e})") from e
    # Everything is written and proven in the staging folder; only a proven model is renamed into
    # place, so a failed proof, an error or Ctrl-C leaves the output (and any earlier model there) as it was.
    # Beside the output: the same file system, so the rename is atomic. Its name is chosen before it is made,
    # inside the block that removes it: a stop just after the mkdir (tempfile.mkdtemp's, before it returned
    # the name) left the folder behind.
    stage: Path | None = out.parent / f".{out.name}.{secrets.token_hex(6)}"
    try:
        try:
            stage.mkdir(mode=0o700)
        except OSError as e:
            stage = None  # not made, or someone else's of that name (FileExistsError): not ours to remove
            raise InputFileError(out, f"cannot write there ({e.strerror or e})") from e
        log.info("collecting %d parity states from %d episodes of the model's environment", args.states,
                 state_episodes(env_config, args.states))
        states = episode_states(net, env_config, ckpt["meta"]["gases"], args.states, args.seed)
        raise_if_stopped()  # a stop whose KeyboardInterrupt a C extension swallowed ends it all the same
        raw = export_onnx(net, ckpt["meta"], stage / "raw.onnx", args.opset)
        log.info("parity: onnxruntime against torch on %d states", len(states))
        par = parity(net, Policy.load(raw, grid_size=env_config.grid_size), states)
        raise_if_stopped()
        if not (par.max_abs_diff <= MAX_ABS_DIFF and par.argmax_agreement >= MIN_FP32_AGREEMENT):
            raise ParityError(f"fp32 export differs from torch (max |dQ| {par.max_abs_diff:.2e}, "
                              f"agreement {par.argmax_agreement:.4f}); nothing written")
        proof = {"states": par.states, "max_abs_diff": par.max_abs_diff, "argmax_agreement": par.argmax_agreement}
        record = dict(proof, tolerance=MAX_ABS_DIFF, seed=args.seed, source=src.name)
        pol = _proven(with_parity(raw, stage / "model.onnx", record), raw, states, env_config.grid_size)
        result = {"onnx": str(out), "bytes": (stage / "model.onnx").stat().st_size, "parity": proof,
                  "latency_us": latency_us(pol, states[len(states) // 2])}
        # An earlier export's int8 model is the quantisation of the model replaced now: removed before that
        # is, so that whatever happens next (the int8 proof fails, Ctrl-C) cannot leave it beside the new
        # fp32 model, as a failed int8 proof did; this run's own is renamed into place only once proven.
        removed = args.overwrite and is_exported_model(q_out)
        if removed:
            q_out.unlink()
            if not args.int8:
                log.info("removed %s, the earlier model's int8 version: export with --int8 for this one's", q_out)
        raise_if_stopped()
        os.replace(stage / "model.onnx", out)
        if args.int8:
            try:
                result["int8"] = _int8(net, out, q_out, stage, states, env_config.grid_size, args, src.name)
            except BaseException:
                if removed:
                    log.warning("%s, the replaced model's int8 version, is removed: no int8 model is beside %s",
                                q_out, out)
                raise
    except ModelMismatchError as e:  # it names a staged file, gone when this ends: name the model exported,
        # or the int8 model it was quantised into (the fp32 model is installed by then, as --json would say)
        raise e.of(q_out if e.path is not None and Path(e.path).name.startswith("int8") else src) from e
    finally:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)
    if not args.int8 and q_out.exists():  # the pair would look like one export
        log.warning("%s is left from an earlier export (not this model's int8 version): remove it, or "
                    "export again with --int8", q_out)
    emit(result, args.json, human)
    return 0


def _int8(net, out: Path, q_out: Path, stage: Path, states, grid_size: int, args, source: str) -> dict:
    """Quantise the installed fp32 model ``out``, prove it and rename it to ``q_out``; its ``result`` entry."""
    from export.exporter import latency_us, parity, quantize_int8, with_parity
    from gdm_edge.policy import Policy

    log.info("int8: quantising, then its argmax agreement on %d states", len(states))
    q_raw = quantize_int8(out, stage / "int8_raw.onnx")
    qpar = parity(net, Policy.load(q_raw, grid_size=grid_size), states)
    if qpar.argmax_agreement < args.min_agreement:
        raise ParityError(f"int8 argmax agreement {qpar.argmax_agreement:.4f} is below --min-agreement "
                          f"{args.min_agreement}; int8 model not written (the fp32 model {out} is)")
    q_record = {"states": qpar.states, "max_abs_diff": qpar.max_abs_diff, "argmax_agreement": qpar.argmax_agreement,
                "min_agreement": args.min_agreement, "seed": args.seed, "source": source}
    qpol = _proven(with_parity(q_raw, stage / "int8.onnx", q_record), q_raw, states, grid_size)
    raise_if_stopped()
    res = {"onnx": str(q_out), "bytes": (stage / "int8.onnx").stat().st_size,
           "argmax_agreement": qpar.argmax_agreement, "max_abs_diff": qpar.max_abs_diff,
           "latency_us": latency_us(qpol, states[len(states) // 2])}
    os.replace(stage / "int8.onnx", q_out)
    return res


def _proven(path: Path, raw: Path, states, grid_size: int, chunk: int | None = None):
    """Load the file about to be installed; its Q-values must equal those of the file that was proven
    (``chunk`` states a call, default parity's: all at once took about 35 KB a state)."""
    from export.exporter import CHUNK, in_chunks
    from gdm_edge.policy import Policy

    pol, ref = Policy.load(path, grid_size=grid_size), Policy.load(raw, grid_size=grid_size)
    chunk = chunk or CHUNK
    if not np.array_equal(in_chunks(pol.q_values, states, chunk), in_chunks(ref.q_values, states, chunk)):
        raise ParityError(f"{path.name}: Q-values changed when the parity record was added; nothing written")
    return pol


cli = entry(main, "gdm-export")
