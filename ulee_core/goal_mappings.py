"""Goal mappings f: S -> G (paper §4.1, Appendix "Environments and Goal Mapping").

A self-imposed goal is f(s_g) for a visited state s_g; it is achieved at step t when f(s_{t+1}) == g on every
entry. Both mappings read the full state (grid and agent position); orientation and pocket are never part of it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ulee_core.config import MAPPINGS

NUM_TILES, NUM_COLORS = 13, 12
COUNTS_DIM = NUM_TILES * NUM_COLORS  # 156 bins: id = tile * 12 + colour


def f_counts(grid: jax.Array, agent_pos: jax.Array) -> jax.Array:
    """Per-object counts over the whole grid.

    grid: (H, W, 2) uint8 (tile, colour); agent_pos: (2,) unused (the agent is not part of the grid).
    Returns (156,) int32. A held object is absent: its cell became floor when it was picked up.
    """
    del agent_pos
    return histogram(grid, jnp.int32)


def f_grid(grid: jax.Array, agent_pos: jax.Array) -> jax.Array:
    """The exact grid (row-major, tile and colour interleaved) followed by the agent's (row, col).

    grid: (H, W, 2) uint8; agent_pos: (2,) int. Returns (H*W*2 + 2,) int32, 340 values for 13x13.
    """
    return jnp.concatenate([grid.reshape(-1).astype(jnp.int32), agent_pos.astype(jnp.int32)])


def get(name: str):
    """The mapping function for a name in MAPPINGS."""
    if name == "f_counts":
        return f_counts
    if name == "f_grid":
        return f_grid
    raise ValueError(f"unknown goal mapping {name!r}; allowed values: {list(MAPPINGS)}")


def goal_dim(name: str, height: int = 13, width: int = 13) -> int:
    """Length of the goal vector of a mapping for an (height, width) grid."""
    get(name)
    return COUNTS_DIM if name == "f_counts" else height * width * 2 + 2


def histogram(cells: jax.Array, dtype=jnp.float32) -> jax.Array:
    """How many cells hold each (tile, colour) id: f_counts over the whole grid, or over any set of cells (the
    25 observed cells for RND).

    cells: (..., 2) uint8. Returns (156,) counts of `dtype`.
    """
    ids = cells[..., 0].astype(jnp.int32) * NUM_COLORS + cells[..., 1].astype(jnp.int32)
    return jnp.zeros(COUNTS_DIM, dtype).at[ids.reshape(-1)].add(1)
