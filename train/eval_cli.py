"""``gdm-eval``: score a policy (baseline, model.pt or model.onnx) with the paper's metrics."""

from __future__ import annotations

from pathlib import Path

from gdm_edge.cli import (MAX_THREADS, ArgumentParser, check_seed, check_suffix, check_writable, emit, entry, file_head,
                          refuse_an_input_as_output, refuse_to_replace, require_extra)
from gdm_edge.env import METRICS
from gdm_edge.errors import ConfigError, InputFileError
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
    p.add_argument("--per-episode", metavar="FILE.csv",
                   help="also write every episode's metrics (episode, seed, gas, reward, unique_cells, mse, "
                        "uncertainty), for paired statistics of your own; an existing file is refused unless "
                        "--overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --per-episode file, if it is one (its header; any other file is refused)")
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
    gases = parse_gas_list(args.gas)
    if args.episodes <= 0:
        raise ConfigError("--episodes", args.episodes, "an integer > 0")
    if args.batch_size <= 0:
        raise ConfigError("--batch-size", args.batch_size, "an integer > 0")
    args.batch_size = min(args.batch_size, args.episodes)  # no batch larger than the run (10**10 was allocated)
    if args.threads is not None and not 0 < args.threads <= MAX_THREADS:
        raise ConfigError("--threads", args.threads, f"an integer in 1..{MAX_THREADS}")
    check_seed("--seed", args.seed)
    if args.device != "cpu":
        from train.dqn import resolve_device

        resolve_device(args.device)  # 'cuda' where this torch has none: one line, not torch's assertion
    per_episode = Path(args.per_episode) if args.per_episode else None
    if per_episode is not None:
        refuse_an_input_as_output([("--per-episode", per_episode)], [("--policy", args.policy), ("--config", args.config)])
        check_suffix("--per-episode", per_episode, [".csv"])
        if not per_episode.parent.is_dir():
            raise InputFileError(per_episode, "its directory does not exist")
        check_writable(per_episode)  # before the episodes, not after them
        if per_episode.is_file() and per_episode.stat().st_size > 0:
            refuse_to_replace(per_episode, "--per-episode", args.overwrite, "a gdm-eval per-episode CSV",
                              is_per_episode, _episodes)
    import torch  # after the checks above: a bad flag is refused at once, not after torch's import

    from train.evaluate import evaluate
    from train.policies import load_policy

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
    if per_episode is not None:
        write_per_episode(per_episode, res, args.seed)
        out["per_episode"] = str(per_episode)
    emit(out, args.json, human)
    return 0


PER_EPISODE_COLUMNS = ("episode", "seed", "gas", *METRICS)
"""The header of a --per-episode file: what tells one (and so what --overwrite may replace)."""


def is_per_episode(path: Path) -> bool:
    """Whether ``path`` is a --per-episode file: its first line is ``PER_EPISODE_COLUMNS``."""
    return file_head(path, 256).split(b"\n", 1)[0].rstrip(b"\r") == ",".join(PER_EPISODE_COLUMNS).encode()


def _episodes(path: Path) -> str:
    """What a --per-episode file holds, for the refusal: ``a per-episode CSV of 8 episodes``."""
    try:
        with open(path, "rb") as fh:
            n = sum(1 for line in fh if line.strip()) - 1
    except OSError:
        return "a per-episode CSV"
    return f"a per-episode CSV of {n} episode{'s' * (n != 1)}"


def write_per_episode(path: Path, res, seed: int) -> None:
    """One CSV row per episode: episode k ran on the plume of (seed, k), of the gas type it names."""
    import csv

    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(PER_EPISODE_COLUMNS)
        for k, gas in enumerate(res.gas):
            w.writerow([k, seed, gas, *(repr(float(res.per_episode[m][k])) for m in METRICS)])
    tmp.replace(path)  # a reader never sees half a file


cli = entry(main, "gdm-eval")
