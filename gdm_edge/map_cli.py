"""``gdm-map flight.jsonl -o map.png [--truth truth.json]``: the GP map of a flight.

The posterior mean and variance of the numpy GP of ``gdm_edge.gp`` (same
kernel and length-scale mode as training) given the flight's valid samples,
the path drawn over them, and with ``--truth`` (a gdm-sim truth file) the
ground truth and the MSE over the free cells. ``--json`` prints the figures.
The figure needs matplotlib (the [train] extra); ``--json`` alone does not.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from gdm_edge.cli import (ArgumentParser, check_suffix, check_writable, emit, entry, refuse_an_input_as_output,
                          require_extra)
from gdm_edge.config import build
from gdm_edge.errors import InputFileError
from gdm_edge.flightlog import load
from gdm_edge.gp import GPConfig, IncrementalGP
from gdm_edge.grid import MAX_GRID, Grid, Obstacle
from gdm_edge.mapping import GridMapping


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-map", description=__doc__)
    p.add_argument("log", help="flight.jsonl written by gdm-fly")
    p.add_argument("-o", "--output", help="PNG to write (default: none with --json, else LOG.png)")
    p.add_argument("--truth", help="gdm-sim --truth-out file: adds the ground truth and the MSE")
    p.add_argument("--json", action="store_true")
    return p


MAX_CONCENTRATION = 1e12
"""The largest reading gdm-map takes, and the largest truth value: squared, their difference stays finite (a
reading of 1e200, a sensor's garbage, made the MSE inf, printed as ``Infinity``, which is no JSON)."""

NEEDS_ANOTHER_PROGRAM = frozenset({"pgf"})
"""Figure formats matplotlib writes only through a program of its own (pgf: LaTeX): refused with the
unknown suffixes, before the fit, not a traceback after it where that program is missing."""


def gp_map(steps: list[dict], grid: Grid, gp_config: GPConfig) -> tuple[np.ndarray, np.ndarray, IncrementalGP]:
    """The GP given each cell's first valid sample (a revisit's reading is not used, as in the mission)."""
    first: dict[int, float] = {}
    for s in steps:
        c = s.get("concentration")
        k = grid.index(tuple(s["cell"]))
        if c is not None and k not in first:
            first[k] = float(c)
    # sized for the samples, not the grid: 'fit' keeps one kernel factor per candidate length scale
    gp = IncrementalGP(grid.coords(), gp_config, max_obs=max(1, len(first)))
    for k, c in first.items():
        gp.observe(k, c)
    return gp.mean.reshape(grid.size, grid.size), gp.var.reshape(grid.size, grid.size), gp


def _finite_number(v, bound: float = math.inf) -> bool:
    """A JSON number (not a bool) that is finite and at most ``bound`` in size; an int too large for a
    float (10**400 in a hand-edited log) is not."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v) and abs(float(v)) <= bound
    except OverflowError:
        return False


def check_steps(path, steps: list[dict], grid: Grid) -> None:
    """Each step record names a cell of the grid and a concentration that is a number or null
    (InputFileError naming the first that does not: a hand-edited or foreign log)."""
    for i, s in enumerate(steps):
        cell, c = s.get("cell"), s.get("concentration")
        ok_cell = (isinstance(cell, list) and len(cell) == 2 and all(isinstance(v, int) and not isinstance(v, bool)
                                                                      for v in cell) and grid.in_bounds(tuple(cell)))
        ok_c = c is None or _finite_number(c, MAX_CONCENTRATION)
        step = s.get("step", 0)
        ok_step = isinstance(step, int) and not isinstance(step, bool) and step >= 0
        if not (ok_cell and ok_c and ok_step):
            what = f"cell {cell!r} is not a cell of the {grid.size}x{grid.size} grid" if not ok_cell else \
                f"concentration {repr(c)[:40]} is not a number of at most {MAX_CONCENTRATION:g} or null" if not ok_c \
                else f"step {step!r} is not a count >= 0"
            raise InputFileError(path, f"step record {i} (step {s.get('step')!r}): {what}")


def check_alignment(truth_path, steps: list[dict], mapping: GridMapping) -> None:
    """The flight's cells are the truth's: each step's logged position (the vehicle's estimate, the sim's
    frame) lies in the cell the log names by the truth's grid placement. Most lying elsewhere is a
    flight placed otherwise than the sim's grid (another --heading, --cell-size, --origin or start
    cell): its MSE would compare each sample with another cell's truth (InputFileError)."""
    placed = [s for s in steps if isinstance(s.get("ned"), list) and len(s["ned"]) == 3
              and all(_finite_number(v, 1e9) for v in s["ned"][:2])]
    off = sum(mapping.ned_to_cell(s["ned"][0], s["ned"][1]) != tuple(s["cell"]) for s in placed)
    if placed and off > len(placed) / 4:  # a few off by the estimate's error near a cell's edge are fine
        raise InputFileError(truth_path, f"its grid is not the flight's: {off} of {len(placed)} steps lie in other "
                             f"cells of the truth's grid (heading {mapping.heading_deg:g}°, cells of "
                             f"{mapping.cell_size_m:g} m, cell (0, 0) at NED {mapping.origin_north_m:g}, "
                             f"{mapping.origin_east_m:g}); fly gdm-fly with the sim's placement (--heading, "
                             "--cell-size, --origin or --start-cell)")


def check_flown_by(truth_path, trajectory, steps: list[dict], mapping: GridMapping) -> None:
    """The truth is the sim's that flew this flight: at each step's vehicle time (the sim's clock, which
    gdm-fly logs as ``t_vehicle_s``) the sim's trajectory has the vehicle's position estimate in the step's
    cell. A truth another gdm-sim wrote (another run, another seed, or a second sim on the same port that
    was never flown) has it elsewhere, or has no trajectory then: its field is another plume, and the MSE
    would score the map against it (InputFileError). A quarter may differ, as in ``check_alignment``."""
    times, where = [], []
    for r in trajectory if isinstance(trajectory, list) else []:
        try:
            t, n, e = (float(r[k]) for k in ("t", "est_north", "est_east"))
        except (TypeError, KeyError, ValueError):
            continue
        if math.isfinite(t) and _finite_number(n, 1e9) and _finite_number(e, 1e9):
            times.append(t)
            where.append((n, e))
    timed = [s for s in steps if _finite_number(s.get("t_vehicle_s"), 1e12)]
    if len(times) < 2 or not timed:  # a hand-made truth (its field alone), or a log with no vehicle times
        return
    order = np.argsort(times, kind="stable")
    times_a = np.asarray(times)[order]
    gap = max(1.0, 2.0 * float(np.median(np.diff(times_a))))  # the trajectory's period, with a margin
    off = 0
    for s in timed:
        t = float(s["t_vehicle_s"])
        i = int(np.clip(np.searchsorted(times_a, t), 1, len(times_a) - 1))
        j = i if abs(times_a[i] - t) < abs(times_a[i - 1] - t) else i - 1
        if abs(times_a[j] - t) > gap or mapping.ned_to_cell(*where[order[j]]) != tuple(s["cell"]):
            off += 1
    if off > len(timed) / 4:
        raise InputFileError(truth_path, f"is not the truth of this flight: at {off} of {len(timed)} steps its "
                             "sim's vehicle was not in the step's cell at the step's vehicle time (the truth of "
                             "another gdm-sim run, or of a sim that was not the one flown); pass the --truth-out "
                             "of the sim gdm-fly flew")


def free_cells(header: dict, size: int, truth: dict | None = None) -> np.ndarray:
    """[l, l] bool: the cells outside the obstacle block, where the metrics average (as in training
    and gdm-eval): the log header's ``obstacle_cells`` (older logs: the default block if ``obstacle``),
    and the truth file's."""
    free = np.ones((size, size), dtype=bool)
    cells = header.get("obstacle_cells")
    if cells is None and header.get("obstacle"):
        cells = Obstacle().cells()
    for r, c in list(cells or []) + list((truth or {}).get("obstacle_cells", [])):
        if not (0 <= r < size and 0 <= c < size):  # a negative index would name a cell from the far side
            raise IndexError(f"obstacle cell {[r, c]} outside the {size}x{size} grid")
        free[r, c] = False
    return free


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    header, steps, footer = load(a.log)
    # an empty -o (an unset "$MAP" in a script) is refused below, not taken for the default LOG.png
    png = a.output if a.output is not None else None if a.json else str(Path(a.log).with_suffix(".png"))
    if png is not None:
        require_extra("train", "matplotlib")
        from matplotlib.backend_bases import FigureCanvasBase

        kinds = set(FigureCanvasBase.get_supported_filetypes()) - NEEDS_ANOTHER_PROGRAM
        refuse_an_input_as_output([("--output", png)], [("LOG", a.log), ("--truth", a.truth)])
        check_suffix("--output", png, [f".{k}" for k in sorted(kinds)], "a figure file")
        check_writable(png)
    try:  # a hand-edited or foreign header: one line naming the log, not a traceback
        size = header.get("grid_size", 16)
        if isinstance(size, bool) or not isinstance(size, int) or not 2 <= size <= MAX_GRID:  # the GP's cells × cells matrix (100000: a 74.5 GiB allocation)
            raise ValueError(f"grid_size {size}: expected an integer in 2..{MAX_GRID}")
        grid = Grid(size)
        env = (header.get("model_meta") or {}).get("env") or {}
        gp_cfg = build(GPConfig, env.get("gp", {}))
        free_cells(header, size)
    except (TypeError, ValueError, AttributeError, IndexError) as e:  # ConfigError too (a ValueError)
        raise InputFileError(a.log, f"not a gdm-fly flight-log header ({e})") from e
    check_steps(a.log, steps, grid)
    if not any(s.get("concentration") is not None for s in steps):  # the prior is no map of this flight
        f = footer if isinstance(footer, dict) else {}
        why = (f"its footer: {f.get('outcome')}" + (f", {f['aborted']}" if f.get("aborted") else "")
               + (f" ({str(f['detail'])[:200]})" if f.get("detail") else "")) if f else \
            "no footer: gdm-fly ended before it wrote one (killed, or still flying)"
        raise InputFileError(a.log, f"holds no gas sample ({len(steps)} step records, every concentration null): "
                             f"nothing to map; {why}")
    mean, var, gp = gp_map(steps, grid, gp_cfg)
    if a.truth:
        import json

        try:
            text = Path(a.truth).read_text()
            if not text.strip():  # gdm-sim reserves the file at start-up and writes it as it stops
                raise InputFileError(a.truth, "empty: gdm-sim writes the truth when it stops (Ctrl-C, or kill: "
                                     "SIGTERM); one still running, or killed with -9, has not written it")
            t = json.loads(text)
            truth = _truth_field(t["field"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputFileError(a.truth, f"not a gdm-sim truth file ({e})") from e
        # before its obstacle, which a truth of another grid may place outside this one
        if truth.shape != (size, size):
            raise InputFileError(a.truth, f"field is {truth.shape}, the flight's grid is {size}x{size}")
        try:
            free = free_cells(header, size, t)
            placement = build(GridMapping, t["mapping"]) if "mapping" in t else None
        except (ValueError, KeyError, TypeError, IndexError) as e:
            raise InputFileError(a.truth, f"not a gdm-sim truth file ({e})") from e
        if placement is not None:
            check_alignment(a.truth, steps, placement)
            check_flown_by(a.truth, t.get("trajectory"), steps, placement)
    else:
        truth, free = None, free_cells(header, size)
    out = {"log": str(a.log), "steps": max((int(s.get("step", 0)) for s in steps), default=0),
           "samples": sum(s.get("concentration") is not None for s in steps),
           "unique_cells": len({tuple(s["cell"]) for s in steps}), "length_scale": gp.length_scale,
           "uncertainty": float(var[free].mean()), "outcome": (footer or {}).get("outcome", "truncated")}
    if truth is not None:
        out["mse"] = float(np.mean((mean - truth)[free] ** 2))
    if png is not None:
        _plot(png, mean, var, gp_cfg.beta**2, steps, truth, out)
        out["png"] = png
    emit(out, a.json, lambda r: "\n".join(f"{k}: {v}" for k, v in r.items()))
    return 0


def _truth_field(field) -> np.ndarray:
    """A truth file's ``field``: rows of JSON numbers, each finite and at most MAX_CONCENTRATION in size
    (ValueError naming the first that is not: a null, a string, which numpy would have read as a number,
    or 1e160, whose square made the MSE inf)."""
    if not isinstance(field, list) or not all(isinstance(row, list) for row in field):
        raise ValueError("field is not a list of rows")
    for r, row in enumerate(field):
        for c, v in enumerate(row):
            if not _finite_number(v, MAX_CONCENTRATION):
                raise ValueError(f"field[{r}][{c}] = {repr(v)[:40]} is not a finite number of at most "
                                 f"{MAX_CONCENTRATION:g}")
    if len({len(row) for row in field}) > 1:
        raise ValueError("field's rows are not all of one length")
    return np.array(field, dtype=float)


def _plot(png: str, mean, var, prior_var: float, steps, truth, info) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # the variance on one scale for every map, 0 to the prior's (beta^2): a colour means one certainty,
    # not the brightest for the least certain cell of a map that is certain everywhere
    panels = [("GP mean", mean, "viridis"), ("GP variance", var, "magma")]
    if truth is not None:
        panels.insert(0, ("ground truth", truth, "viridis"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.2))
    path = np.array([s["cell"] for s in steps]) if steps else np.zeros((0, 2))
    vmax = max(float(np.nanmax(mean)), float(np.nanmax(truth)) if truth is not None else 0.0)
    for ax, (title, img, cmap) in zip(np.atleast_1d(axes), panels):
        im = ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax if cmap == "viridis" else prior_var)
        if len(path):
            ax.plot(path[:, 1], path[:, 0], "-", color="w", lw=1.2, alpha=0.8)
            ax.plot(path[0, 1], path[0, 0], "s", color="lime", ms=8)
        ax.set_title(title)
        fig.colorbar(im, ax=ax, fraction=0.046)
    sub = f"{info['samples']} samples, {info['unique_cells']} cells, ℓ = {info['length_scale']:g}"
    if "mse" in info:
        sub += f", MSE {info['mse']:.3g}"
    fig.suptitle(sub)
    fig.tight_layout()
    fig.savefig(png, dpi=80)
    plt.close(fig)


cli = entry(main, "gdm-map")
