"""``gdm-eval``: score a policy (baseline, model.pt or model.onnx) with the paper's metrics."""

from __future__ import annotations

from gdm_edge.cli import ArgumentParser, emit, entry, require_extra
from gdm_edge.errors import ConfigError
from gdm_edge.plume import parse_gas_list


def build_parser() -> ArgumentParser:
    from train.envconfig_cli import add_env_flags

    p = ArgumentParser(prog="gdm-eval", description=__doc__)
    p.add_argument("--policy", required=True, help="random | greedy | lawnmower | limit (unconstrained max-variance sampler) | PATH.pt | PATH.onnx")
    p.add_argument("--gas", default="neutral", help="gas name, A-F, a comma list, or 'all' (each episode draws one)")
    p.add_argument("--episodes", type=int, default=1000, help="test episodes (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="episode k uses seed (S, k)")
    p.add_argument("--config", help="TOML with environment fields (an [env] table or top-level)")
    p.add_argument("--batch-size", type=int, default=500, help="episodes stepped together")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's, one per core)")
    p.add_argument("--no-mask", action="store_true", help="learnt policies: let blocked moves through (paper: stay and penalise)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_env_flags(p)
    return p


def human(r: dict) -> str:
    m = r["metrics"]
    lines = [f"{r['policy']} on {r['gas']} ({r['episodes']} episodes, obstacle={r['obstacle']}, {r['wall_s']:.1f} s)"]
    for k in ("reward", "unique_cells", "mse", "uncertainty"):
        lines.append(f"  {k:13s} {m[k]['mean']:9.4f} ± {m[k]['std']:.4f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    require_extra("train", "torch", "tqdm")
    from train.evaluate import evaluate
    from train.policies import load_policy

    gases = parse_gas_list(args.gas)
    if args.episodes <= 0:
        raise ConfigError("--episodes", args.episodes, "an integer > 0")
    if args.batch_size <= 0:
        raise ConfigError("--batch-size", args.batch_size, "an integer > 0")
    if args.threads is not None and args.threads <= 0:
        raise ConfigError("--threads", args.threads, "an integer > 0")
    import torch

    # Always set: torch's set_num_threads also turns MKL's dynamic threading off, which
    # otherwise may use fewer threads on a busy machine and change the float64 GP's
    # round-off (seen once: run-to-run means differing in the 13th digit).
    torch.set_num_threads(args.threads or torch.get_num_threads())
    policy, cfg = load_policy(args.policy, args, seed=args.seed, device=args.device, mask=not args.no_mask)
    res = evaluate(policy, cfg, gases, args.episodes, args.seed, args.batch_size, args.device,
                   progress=not args.no_progress, desc=f"{policy.name}/{args.gas}")
    out = {
        "policy": policy.name,
        "gas": ",".join(gases) if len(gases) > 1 else gases[0],
        "episodes": args.episodes,
        "obstacle": bool(cfg.obstacle),
        "seed": args.seed,
        "wall_s": round(res.wall_s, 3),
        "metrics": res.summary(),
    }
    emit(out, args.json, human)
    return 0


cli = entry(main, "gdm-eval")
