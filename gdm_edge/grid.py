"""The grid world: cells, the four actions, neighbours and blocked moves.

This is the one definition of the grid and of the action order used by
training, export metadata, the runtime and the simulator (DESIGN.md).

A grid is ``size × size`` cells; cell ``(i, j)`` has ``i`` the row and ``j``
the column.  Cells are also addressed by a flat index ``k = i * size + j``.
Row ``i`` grows "down" (towards the bottom of a figure), column ``j`` grows
"right".  A move off the grid or into an obstacle leaves the robot where it is.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from gdm_edge.errors import ConfigError


class Action(enum.IntEnum):
    """The four moves, in the fixed order the Q-network's outputs use."""

    UP = 0
    DOWN = 1
    LEFT = 2
    RIGHT = 3


#: Action names in output order, as stored in model metadata.
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in Action)

#: (d_row, d_col) per action, indexed by the action value.
ACTION_DELTAS: np.ndarray = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)

Cell = tuple[int, int]


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned block of cells the robot may not enter."""

    row: int = 6
    """Top row of the block."""
    col: int = 7
    """Left column of the block."""
    height: int = 3
    """Rows covered (the paper's block is 3×2)."""
    width: int = 2
    """Columns covered."""

    def cells(self) -> list[Cell]:
        return [(self.row + di, self.col + dj) for di in range(self.height) for dj in range(self.width)]


#: Largest grid side where a GP maps it (EnvConfig, gdm-map, gdm-fly): training's batched GP keeps a
#: (side²)² kernel per length scale (64: 4096 cells, 134 MB each in float64; 805 MB for the six default
#: candidates), and gdm_edge.gp.IncrementalGP only the rows of the cells it observed.  A Grid itself
#: (a plume's field) may be larger.
MAX_GRID = 64


@dataclass(frozen=True)
class Grid:
    """A square 4-connected grid with an optional obstacle block."""

    size: int = 16
    obstacle: Obstacle | None = None

    def __post_init__(self) -> None:
        if int(self.size) != self.size or self.size < 2:
            raise ConfigError("grid_size", self.size, "an integer >= 2")
        if self.obstacle is not None:
            for cell in self.obstacle.cells():
                if not self.in_bounds(cell):
                    raise ConfigError("obstacle", self.obstacle, f"a block inside the {self.size}x{self.size} grid")

    # -- indexing ---------------------------------------------------------
    @property
    def n_cells(self) -> int:
        return self.size * self.size

    def index(self, cell: Cell) -> int:
        return int(cell[0]) * self.size + int(cell[1])

    def cell(self, index: int) -> Cell:
        return divmod(int(index), self.size)

    def in_bounds(self, cell: Cell) -> bool:
        return 0 <= cell[0] < self.size and 0 <= cell[1] < self.size

    # -- obstacle ---------------------------------------------------------
    @functools.cached_property
    def _obstacle_mask(self) -> np.ndarray:
        mask = np.zeros((self.size, self.size), dtype=bool)
        if self.obstacle is not None:
            o = self.obstacle
            mask[o.row : o.row + o.height, o.col : o.col + o.width] = True
        mask.setflags(write=False)
        return mask

    def obstacle_mask(self) -> np.ndarray:
        """Boolean ``[size, size]``, True on obstacle cells (read-only)."""
        return self._obstacle_mask

    def is_free(self, cell: Cell) -> bool:
        return self.in_bounds(cell) and not self.obstacle_mask()[cell]

    def free_mask(self) -> np.ndarray:
        return ~self.obstacle_mask()

    def check_start(self, cell: Cell) -> Cell:
        """Validate a start cell; raise ConfigError naming it otherwise."""
        cell = (int(cell[0]), int(cell[1]))
        if not self.in_bounds(cell):
            raise ConfigError("start_cell", f"{cell[0]},{cell[1]}", f"a cell with 0 <= i, j < {self.size}")
        if not self.is_free(cell):
            raise ConfigError("start_cell", f"{cell[0]},{cell[1]}", "a cell outside the obstacle block")
        return cell

    # -- moves ------------------------------------------------------------
    def target(self, cell: Cell, action: int) -> Cell:
        """The cell an action aims at (may be off-grid or an obstacle)."""
        d = ACTION_DELTAS[int(action)]
        return (int(cell[0] + d[0]), int(cell[1] + d[1]))

    def move(self, cell: Cell, action: int) -> tuple[Cell, bool]:
        """Apply an action. Returns ``(new_cell, blocked)``; blocked moves stay."""
        t = self.target(cell, action)
        if self.is_free(t):
            return t, False
        return (int(cell[0]), int(cell[1])), True

    def valid_actions(self, cell: Cell) -> np.ndarray:
        """Boolean ``[4]``: True where the action leads to a free in-grid cell."""
        return np.array([self.is_free(self.target(cell, a)) for a in Action], dtype=bool)

    def neighbours(self, cell: Cell) -> list[Cell]:
        return [self.target(cell, a) for a in Action if self.is_free(self.target(cell, a))]

    def transition_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised moves: ``next_index[k, a]`` and ``blocked[k, a]`` for every cell index.

        The batched environment indexes these tables instead of re-deriving
        the move rule, so the rule exists once.
        """
        nxt = np.empty((self.n_cells, 4), dtype=np.int64)
        blocked = np.empty((self.n_cells, 4), dtype=bool)
        for k in range(self.n_cells):
            c = self.cell(k)
            for a in Action:
                new, b = self.move(c, a)
                nxt[k, a] = self.index(new)
                blocked[k, a] = b
        return nxt, blocked

    def coords(self) -> np.ndarray:
        """``[n_cells, 2]`` float64 (row, col) of every cell centre, in cell units."""
        ii, jj = np.meshgrid(np.arange(self.size), np.arange(self.size), indexing="ij")
        return np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64)


def parse_cell(text: str | Iterable[int], name: str = "start_cell") -> Cell:
    """Parse ``"I,J"`` (or a 2-sequence) into a cell; ConfigError otherwise."""
    if isinstance(text, str):
        parts = text.replace(" ", "").split(",")
    else:
        parts = list(text)
    try:
        if len(parts) != 2:
            raise ValueError
        return (int(parts[0]), int(parts[1]))
    except (TypeError, ValueError):
        raise ConfigError(name, text, "two integers 'I,J'") from None
