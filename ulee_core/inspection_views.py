"""Pictures of `inspection`'s data: the lifetime as an animation and a strip of episode starts, visitation heat
maps, ULEE's candidates coloured by predicted difficulty, and the Difficulty Predictor's calibration.

Grids are drawn by XLand-MiniGrid's own renderer (xminigrid.rendering.rgb_render), frames composed with
Pillow and written with imageio, plots with matplotlib.
"""

from __future__ import annotations

import types
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import colors as mcolors
from PIL import Image, ImageDraw, ImageFont
from xminigrid.rendering.rgb_render import render

from ulee_core import envs as envs_lib
from ulee_core import io
from ulee_core.inspection import (
    BenchmarkSample,
    Calibration,
    CurriculumSample,
    LifetimeRecord,
    counts_change,
    describe_goal,
)

ACTIONS = ("forward", "right", "left", "pick up", "put down", "toggle")  # xminigrid's action ids
_REACHED = (40, 170, 60)  # frame border on a step that reaches the goal


def grid_image(grid: np.ndarray, pos=None, direction: int = 0, tile_size: int = 16, view: bool = True) -> np.ndarray:
    """(H * tile_size, W * tile_size, 3) uint8 picture of a grid (H, W, 2), with the agent at pos (and its
    field of view lightened) when pos is given."""
    agent = None if pos is None else types.SimpleNamespace(position=np.asarray(pos), direction=int(direction))
    # xminigrid's renderer lightens a view_size square in front of the agent; 1 marks the agent's cell only
    size = envs_lib.VIEW_SIZE if view and agent is not None else 1
    return render(np.asarray(grid), agent, size, tile_size)


def environments_figure(samples: list[BenchmarkSample], tile_size: int = 16, title: str = "") -> plt.Figure:
    """Paper Fig. 1: one row per benchmark, its sampled environments at s0 (the agent, its field of view
    lightened), each titled with its goal and its number of rules; `title`: what was drawn (provenance)."""
    cols = max(len(s.grid) for s in samples)
    fig, axes = plt.subplots(len(samples), cols, figsize=(2.6 * cols, 2.9 * len(samples)), squeeze=False)
    for row, s in zip(axes, samples):
        for i, ax in enumerate(row):
            ax.axis("off")
            if i >= len(s.grid):
                continue
            ax.imshow(grid_image(s.grid[i], s.pos[i], s.direction[i], tile_size))
            rules = int(s.num_rules[i])
            ax.set_title(f"{describe_goal(s.goal[i])}\n{rules} rule{'s' * (rules != 1)}", fontsize=7)
        row[0].text(-0.08, 0.5, s.name, transform=row[0].transAxes, rotation=90, ha="right", va="center")
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return fig


# the tiles a grid picture shows, in xminigrid's ids (tile, colour): what each looks like, named
LEGEND_TILES = (
    ("floor", (1, 0)),
    ("wall", (2, 6)),
    ("ball", (3, 3)),
    ("square", (4, 3)),
    ("pyramid", (5, 3)),
    ("hexagon", (11, 3)),
    ("star", (12, 3)),
    ("key", (7, 3)),
    ("goal tile", (6, 2)),
    ("locked door", (8, 5)),
    ("closed door", (9, 5)),
    ("open door", (10, 5)),
)


def tile_legend(tile_size: int = 24) -> plt.Figure:
    """Every kind of tile once, named (objects in blue; a rule's colours vary): a key drawn small is the tile
    that reads as "!" in the grid pictures."""
    fig, axes = plt.subplots(1, len(LEGEND_TILES), figsize=(0.9 * len(LEGEND_TILES), 1.3))
    for ax, (name, tile) in zip(axes, LEGEND_TILES):
        ax.imshow(grid_image(np.array([[tile]], np.uint8), tile_size=tile_size))
        ax.set_title(name, fontsize=7)
        ax.axis("off")
    fig.suptitle('the tiles of the grid pictures (a key, drawn small, reads as "!")', fontsize=8)
    return fig


def save_figure(fig: plt.Figure, path) -> Path:
    """Write a figure as PNG atomically (no half-written file is left behind)."""
    path = Path(path)
    io.atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, metadata={"Software": None}))
    return path


def frame_steps(record: LifetimeRecord, max_frames: int | None = None) -> np.ndarray:
    """The steps an animation shows: every step, or at most max_frames of them spread evenly, always with each
    episode's first and last step and every step that reaches the goal (a GIF of a 256-step episode stays
    small and still shows how each episode ends)."""
    T = record.num_steps
    if max_frames is None or T <= max_frames:
        return np.arange(T)
    if max_frames < 1:
        raise ValueError(f"max_frames={max_frames}; allowed values: >= 1 (or None: every step)")
    keep = set(np.linspace(0, T - 1, max_frames).round().astype(int).tolist())
    keep |= set(record.first_steps().tolist()) | set(record.last_steps().tolist())
    keep |= set(np.flatnonzero(record.reward > 0).tolist())
    return np.array(sorted(keep))


def frame_images(record: LifetimeRecord, tile_size: int = 16, steps: np.ndarray | None = None) -> list[np.ndarray]:
    """One picture per step of the lifetime (or of `steps`, `frame_steps`): the grid with the agent, the
    agent's own view beside it, and a caption (episode, step, return so far, the action, the mu_eval goal); a
    green border where the step reaches the goal. Returns arrays of one shape (h, w, 3) uint8."""
    shown = set(range(record.num_steps) if steps is None else np.asarray(steps).tolist())
    goal = describe_goal(record.goal)
    returns = np.zeros(record.num_episodes)
    step_in_episode = 0
    font = ImageFont.load_default(size=11)
    frames = []
    for t in range(record.num_steps):  # every step counts towards the captions, the shown ones are drawn
        ep = int(record.episode[t])
        returns[ep] += record.reward[t]
        if t in shown:
            caption = (
                f"episode {ep + 1}/{record.num_episodes}  step {step_in_episode + 1}  return {returns[ep]:.2f}",
                f"action: {ACTIONS[int(record.action[t])]}"
                + (f"  skill {int(record.skill[t])}" if record.skill.any() else ""),
                f"goal: {goal}",
            )
            frames.append(_frame(record, t, tile_size, caption, font))
        step_in_episode = 0 if record.done[t] else step_in_episode + 1
    return frames


def _frame(record: LifetimeRecord, t: int, tile_size: int, caption: tuple[str, ...], font) -> np.ndarray:
    world = grid_image(record.grid[t], record.pos[t], record.direction[t], tile_size)
    V = record.view.shape[1]  # the agent sits at the view's bottom centre, facing up
    view = grid_image(record.view[t], (V - 1, V // 2), 0, tile_size, view=False)
    h = world.shape[0]
    view = np.asarray(Image.fromarray(view).resize((h * view.shape[1] // view.shape[0], h), Image.NEAREST))
    band = 3 * 12 + 6
    canvas = Image.new("RGB", (world.shape[1] + view.shape[1] + 12, h + band + 8), "white")
    canvas.paste(Image.fromarray(world), (4, 4))
    canvas.paste(Image.fromarray(view), (world.shape[1] + 8, 4))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(caption):
        draw.text((4, h + 8 + 12 * i), line, fill=(0, 0, 0), font=font)
    if record.reward[t] > 0:
        draw.rectangle([0, 0, canvas.width - 1, canvas.height - 1], outline=_REACHED, width=4)
        draw.text((world.shape[1] + 8, h - 12), "goal reached", fill=_REACHED, font=font)
    return np.asarray(canvas)


def write_animation(frames: list[np.ndarray], path, fps: int = 10) -> Path:
    """Write frames as a looping GIF (or MP4 when path ends in .mp4), atomically; returns the path."""
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"animation path {str(path)!r}: allowed suffixes: ['.gif', '.mp4']")
    if path.suffix == ".gif":
        write = lambda tmp: iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000 / fps, loop=0)
    else:
        write = lambda tmp: iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=fps)
    io.atomic(path, write)
    return path


def episode_strip(record: LifetimeRecord, tile_size: int = 12, max_panels: int = 10) -> plt.Figure:
    """The last step of each episode (up to max_panels): where it ended, titled with its return and whether it
    reached the goal (every episode starts from the same s0 on XLand, so its first steps are all alike)."""
    ends = record.last_steps()[:max_panels]
    returns = record.episode_returns()
    fig, axes = plt.subplots(1, len(ends), figsize=(2.2 * len(ends), 2.6), squeeze=False)
    for ax, t in zip(axes[0], ends):
        ep = int(record.episode[t])
        ax.imshow(grid_image(record.grid[t], record.pos[t], record.direction[t], tile_size))
        how = "goal reached" if record.reached()[t] else "out of steps"
        ax.set_title(f"episode {ep + 1}: {how}\nreturn {returns[ep]:.2f}", fontsize=8)
        ax.axis("off")
    fig.suptitle(f"{record.label}: {describe_goal(record.goal)}", fontsize=9)
    fig.tight_layout()
    return fig


def heatmaps(
    counts: np.ndarray, background: np.ndarray, titles: list[str], suptitle: str = "", marks: np.ndarray | None = None
) -> plt.Figure:
    """Visitation counts (G, H, W) over the grid `background` (H, W, 2) at s0, one panel per group, log colour.
    marks: (K, 2) cells framed in every panel (the goal's objects, `inspection.goal_cells`)."""
    G, H, W = counts.shape
    fig, axes = plt.subplots(1, G, figsize=(2.6 * G, 2.8), squeeze=False)
    base = grid_image(background, tile_size=8)
    vmax = max(int(counts.max()), 1)
    for ax, c, title in zip(axes[0], counts, titles):
        ax.imshow(base, extent=(0, W, H, 0))
        shown = np.ma.masked_equal(c, 0)
        im = ax.imshow(shown, extent=(0, W, H, 0), cmap="YlOrRd", alpha=0.85, norm=mcolors.LogNorm(1, vmax))
        for r, col in [] if marks is None else marks:  # a cyan frame: not in the counts' colour map
            ax.add_patch(plt.Rectangle((col, r), 1, 1, fill=False, edgecolor="#00e5ff", linewidth=1.6))
        ax.set_title(f"{title}\n{int((c > 0).sum())} cells, {int(c.sum())} steps", fontsize=8)
        ax.axis("off")
    if marks is not None and len(marks):
        axes[0][0].plot([], [], "s", mfc="none", mec="#00e5ff", label="goal objects at s0")
        axes[0][0].legend(loc="upper left", bbox_to_anchor=(0, -0.02), fontsize=7, frameon=False)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="steps on the cell")
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    return fig


def curriculum_figure(sample: CurriculumSample, env: int = 0, tile_size: int = 8, max_candidates: int = 35):
    """One environment of a curriculum sample: each candidate goal state rendered, framed in the colour of its
    d_hat (viridis), faded when outside [LB, UB], the drawn goal starred; below, d_hat per candidate with the
    bounds and the share of draws that picked each candidate."""
    d, picks = sample.d_hat[env], sample.picks[env]
    C = min(len(d), max_candidates)
    cols = min(C, 7)
    rows = -(-C // cols)
    fig = plt.figure(figsize=(1.6 * cols, 1.7 * rows + 2.6))
    grid_spec = fig.add_gridspec(rows + 1, cols, height_ratios=[1.0] * rows + [1.4])
    cmap, norm = plt.get_cmap("viridis"), mcolors.Normalize(0, 1)
    inside = (d >= sample.lower_bound) & (d <= sample.upper_bound)
    for c in range(C):
        ax = fig.add_subplot(grid_spec[c // cols, c % cols])
        img = grid_image(sample.grid[env, c], sample.pos[env, c], view=False, tile_size=tile_size)
        ax.imshow(img, alpha=1.0 if inside[c] else 0.35)
        for spine in ax.spines.values():
            spine.set_edgecolor(cmap(norm(d[c])))
            spine.set_linewidth(4 if c == sample.chosen[env] else 2.5)
        star = " \u2605 drawn" if c == sample.chosen[env] else ""
        change = counts_change(sample.s0_grid[env], sample.grid[env, c])  # f_counts(s_g) against f_counts(s0)
        ax.set_title(f"#{c} d\u0302={d[c]:.2f}{star}\ncounts: {change}", fontsize=6)
        ax.set_xticks([])
        ax.set_yticks([])
    ax = fig.add_subplot(grid_spec[rows, :])
    ax.axhspan(sample.lower_bound, sample.upper_bound, color="tab:green", alpha=0.12, label="[LB, UB]")
    ax.scatter(np.arange(C), d[:C], c=d[:C], cmap=cmap, norm=norm, s=25, zorder=3)
    ax.set_ylim(0, 1)
    ax.set_ylabel("predicted difficulty d\u0302")
    ax.set_xlabel("candidate (every n-th state of the goal search; #0 is s0)")
    twin = ax.twinx()
    twin.bar(np.arange(C), picks[:C], color="tab:orange", alpha=0.4, label="share of draws")
    twin.set_ylabel("share of draws", color="tab:orange")
    twin.set_ylim(0, max(float(picks.max()), 1e-9) * 1.15)
    ax.set_zorder(twin.get_zorder() + 1)  # the d_hat points above the bars
    ax.patch.set_visible(False)
    ax.legend(loc="upper left", fontsize=7)
    fig.suptitle(
        f"ULEE curriculum at batch {sample.batch} ({sample.sampling} sampling), environment {env}: "
        f"{int(inside[:C].sum())} of {C} candidates in [{sample.lower_bound}, {sample.upper_bound}]",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def calibration_figure(calibrations: dict[str, Calibration]) -> plt.Figure:
    """Binned mean d_hat against the realised failure rate, with the diagonal, one line per checkpoint label;
    the mean absolute error in the legend, the goals per bin as marker size and written beside its point."""
    fig, ax = plt.subplots(figsize=(4.4, 4.0))
    ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
    for name, cal in calibrations.items():
        t = cal.table[cal.table.goals > 0]
        ax.plot(t.mean_predicted, t.realised, marker="o", lw=1.2, label=f"{name} (MAE {cal.mean_abs_error:.3f})")
        ax.scatter(t.mean_predicted, t.realised, s=8 + 60 * t.goals / t.goals.max(), alpha=0.3)
        for x, y, n in zip(t.mean_predicted, t.realised, t.goals):  # the goals behind each point
            ax.annotate(str(int(n)), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=6)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted difficulty d\u0302 (bin mean)")
    ax.set_ylabel("realised failure rate d\u0303 (last K episodes)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title("Difficulty Predictor calibration", fontsize=9)
    fig.tight_layout()
    return fig
