"""``gdm-export MODEL.pt [-o MODEL.onnx] [--int8] [--opset N]``: ONNX with metadata and a parity proof."""

from __future__ import annotations

import os
from pathlib import Path

from gdm_edge.cli import ArgumentParser, emit, entry, require_extra
from gdm_edge.errors import ConfigError, GdmError

MAX_ABS_DIFF, MIN_FP32_AGREEMENT = 1e-4, 1.0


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    require_extra("train", "torch", "onnx")
    if args.states < 1000:
        raise ConfigError("--states", args.states, "an integer >= 1000")
    if not 0.0 <= args.min_agreement <= 1.0:
        raise ConfigError("--min-agreement", args.min_agreement, "a fraction in [0, 1]")
    from export.exporter import episode_states, export_onnx, latency_us, parity, quantize_int8
    from gdm_edge.policy import Policy
    from train.checkpoint import load_model

    src = Path(args.model)
    net, env_config, ckpt = load_model(src)
    out = Path(args.output) if args.output else src.with_suffix(".onnx")
    if out.suffix != ".onnx":
        raise ConfigError("--output", str(out), "a path ending in .onnx")
    export_onnx(net, ckpt["meta"], out, args.opset)
    pol = Policy.load(out, grid_size=env_config.grid_size)
    states = episode_states(net, env_config, ckpt["meta"]["gases"], args.states, args.seed)
    par = parity(net, pol, states)
    if par.max_abs_diff > MAX_ABS_DIFF or par.argmax_agreement < MIN_FP32_AGREEMENT:
        os.remove(out)
        raise ParityError(f"fp32 export differs from torch (max |dQ| {par.max_abs_diff:.2e}, "
                          f"agreement {par.argmax_agreement:.4f}); nothing written")
    result = {
        "onnx": str(out), "bytes": out.stat().st_size,
        "parity": {"states": par.states, "max_abs_diff": par.max_abs_diff, "argmax_agreement": par.argmax_agreement},
        "latency_us": latency_us(pol, states[len(states) // 2]),
    }
    if args.int8:
        q_out = out.with_name(out.stem + ".int8.onnx")
        quantize_int8(out, q_out)
        qpol = Policy.load(q_out, grid_size=env_config.grid_size)
        qpar = parity(net, qpol, states)
        if qpar.argmax_agreement < args.min_agreement:
            os.remove(q_out)
            raise ParityError(f"int8 argmax agreement {qpar.argmax_agreement:.4f} is below --min-agreement "
                              f"{args.min_agreement}; int8 model not written (the fp32 model {out} is)")
        result["int8"] = {"onnx": str(q_out), "bytes": q_out.stat().st_size, "argmax_agreement": qpar.argmax_agreement,
                          "max_abs_diff": qpar.max_abs_diff, "latency_us": latency_us(qpol, states[len(states) // 2])}
    emit(result, args.json, human)
    return 0


cli = entry(main, "gdm-export")
