"""Figure for docs/plume.md: one field per stability class, and one with the obstacle.

    python scripts/plot_plumes.py --seed 0 -o docs/img/plumes.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gdm_edge.env import EnvConfig, episode_rng
from gdm_edge.plume import GAS_NAMES, Plume, sample_plume


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-o", "--out", default="docs/img/plumes.png")
    a = ap.parse_args()
    cfg, cfg_obs = EnvConfig(), EnvConfig(obstacle=True)
    fig, axes = plt.subplots(2, 4, figsize=(14, 7))
    panels = [(g, cfg) for g in GAS_NAMES] + [("neutral", cfg_obs), ("very_unstable", cfg_obs)]
    for k, (ax, (gas, c)) in enumerate(zip(axes.ravel(), panels)):
        grid = c.grid
        rng = episode_rng((a.seed, k))
        p = sample_plume(rng, gas, grid, c.plume)
        if k == 7:  # the paper's case: wind from top to bottom onto the block, showing its shadow
            p = Plume(gas, 2.0, 7.5, 0.0, c.plume, grid.obstacle)
        f = p.field(grid)
        im = ax.imshow(f, cmap="viridis", origin="upper")
        ax.plot(p.source_col, p.source_row, "r*", ms=12)
        w = p.wind_unit
        ax.arrow(p.source_col, p.source_row, 2.5 * w[1], 2.5 * w[0], color="w", head_width=0.5)
        if c.obstacle:
            m = np.ma.masked_where(~grid.obstacle_mask(), np.ones_like(f))
            ax.imshow(m, cmap="cool", alpha=0.9, origin="upper")
        ax.set_title(f"{gas}{' + obstacle' if c.obstacle else ''}\nmax {f.max():.2f}", fontsize=9)
        ax.set_xticks([]), ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"Eq. 6 plumes on the 16x16 grid (seed {a.seed}; red star = source, arrow = wind)")
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=80)
    print(a.out)


if __name__ == "__main__":
    main()
