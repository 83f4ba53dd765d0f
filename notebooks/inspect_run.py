# %% [markdown]
# # Inspect a run
# Watch one lifetime of a trained policy (or the random policy) as an animation, see where it goes in its first
# and last episode, and, for a ULEE run, the goals its curriculum proposes and whether its Difficulty Predictor
# knows what it predicts. Every picture comes from `ulee_core.inspection` (data) and
# `ulee_core.inspection_views` (drawing); this notebook only calls and shows them.

# %% tags=["parameters"]
# run_dir: a run directory, a shipped checkpoint (the default: the cpu preset's ULEE, seed 0, 96 batches) or "random"
run_dir = "results/cpu/checkpoints/ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0"
step = -1  # checkpoint batch to inspect (-1: the newest intact one)
benchmark = ""  # evaluation benchmark ("": the run's own; required for the random policy)
env_index = -1  # which of the exploration protocol's mu_eval environments to watch (-1: the first with a success)
success_search = 16  # env_index -1: environments 0, 1, ... tried in order for a lifetime that reaches its goal
episodes = 3  # episodes of the lifetime to record
more_lifetimes = 3  # further environments (the next indices after the watched one) shown as a table and strips
seed = 0  # (random policy) the training seed whose environments are used
preset = "cpu"  # (random policy) the preset whose episode horizon and benchmark size are used
tile_size = 16  # pixels per grid cell in the animation
fps = 12  # animation frames per second
max_frames = 240  # at most this many steps in the animation (evenly spread; each episode's ends and goal steps kept)
animation = "inspect_lifetime.gif"  # where the animation is written (.gif or .mp4)
curriculum_envs = 2  # ULEE: fresh environments whose candidate goals are drawn
calibration_rounds = 4  # ULEE: batches of the run's num_envs goals for the calibration

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("inspect_run", globals())  # the injected values as its typed record

# %%
import matplotlib.pyplot as plt
import pandas as pd
from IPython.display import Image, display

from ulee_core import evaluate, inspection
from ulee_core import inspection_views as inspection_views

# run_dir: a training run directory (runs/<preset>/<run>), a shipped checkpoint (results/<preset>/checkpoints/<run>;
# the default is the cpu preset's ULEE, seed 0, at 96 batches, in the box) or "random"; a relative path is also
# looked up from the repository root (JupyterLab starts this kernel in notebooks/)
run_dir = inspection.resolve_run_dir(run_dir)
if run_dir == "random":
    who = evaluate.random_policy(seed, preset)
    checkpoint = None
else:
    checkpoint = inspection.load_checkpoint(run_dir, None if step < 0 else step)
    who = evaluate.from_checkpoint(run_dir, checkpoint.step)
if env_index < 0:  # the rule: the first environment in index order whose lifetime reaches its goal
    env_index, record, found = inspection.record_first_success(who, benchmark or None, episodes, success_search)
    print(
        f"environment {env_index}: the first of 0..{success_search - 1} whose lifetime reaches its goal"
        if found
        else f"none of environments 0..{success_search - 1} reaches its goal in {episodes} episodes: environment 0"
    )
else:
    record = inspection.record_lifetime(who, benchmark or None, env_index=env_index, episodes=episodes)
print(f"{record.label}: {record.num_steps} steps, {record.num_episodes} episodes")
print("goal:", inspection.describe_goal(record.goal))
print("episode returns:", record.episode_returns().round(3).tolist())

# %% [markdown]
# ## What the tiles are
# Every kind of tile of the pictures below, named. A key drawn small (the curriculum's candidates, the episode
# strip) reads as "!".

# %%
inspection_views.tile_legend()
plt.show()

# %% [markdown]
# ## The lifetime, one frame per step
# Left: the grid (the agent's field of view lightened); right: what the agent sees. A green frame marks a step
# that reaches the goal.

# %%
steps = inspection_views.frame_steps(record, max_frames)  # every step up to max_frames, then spread out
frames = inspection_views.frame_images(record, tile_size=tile_size, steps=steps)
path = inspection_views.write_animation(frames, animation, fps=fps)
print(f"{len(frames)} frames of {record.num_steps} steps -> {path} ({path.stat().st_size / 1e6:.1f} MB)")
if path.suffix == ".gif":
    display(Image(data=path.read_bytes(), format="gif"))

# %% [markdown]
# ## How each episode ends
# With a fixed s0 every episode starts from the same state; its last step shows where the agent got to, and
# whether it reached the goal or ran out of steps.

# %%
inspection_views.episode_strip(record)
plt.show()

# %% [markdown]
# ## More lifetimes
# One lifetime is an anecdote: the next environments of the protocol (indices after the watched one), each with
# its goal, its episodes' returns and where each episode ended.

# %%
others = [
    inspection.record_lifetime(who, benchmark or None, env_index=env_index + 1 + i, episodes=episodes)
    for i in range(more_lifetimes)
]
for i, rec in enumerate(others):
    inspection_views.episode_strip(rec)
    plt.gcf().suptitle(f"environment {env_index + 1 + i}: {inspection.describe_goal(rec.goal)}", fontsize=9)
    plt.show()
pd.DataFrame(
    [
        dict(
            environment=env_index + i,
            goal=inspection.describe_goal(rec.goal),
            steps=rec.num_steps,
            episode_returns=rec.episode_returns().round(3).tolist(),
            goal_reached=bool(rec.reached().any()),
        )
        for i, rec in enumerate([record, *others])
    ]
)

# %% [markdown]
# ## Where it goes
# Steps per cell in the first and the last recorded episode (does it explore first and exploit later?), and for
# DIAYN one map per skill. Cyan frames mark the objects the goal names, where they lie at s0.

# %%
counts = inspection.episode_visitation(record)
goal_at = inspection.goal_cells(record.goal, record.grid[0])  # framed: the objects the goal names, at s0
titles = ["first episode", "last episode"]
inspection_views.heatmaps(counts[[0, -1]], record.grid[0], titles, suptitle=record.label, marks=goal_at)
plt.show()
if who.skills is not None:
    per_skill = inspection.skill_visitation(record, who.skills.num_skills)
    used = [s for s in range(who.skills.num_skills) if per_skill[s].any()]
    inspection_views.heatmaps(
        per_skill[used], record.grid[0], [f"skill {s}" for s in used], "DIAYN: steps per skill", marks=goal_at
    )
    plt.show()

# %% [markdown]
# ## ULEE's curriculum
# For fresh environments: every candidate goal of the checkpoint's goal search, framed in the colour of its
# predicted difficulty (faded outside [LB, UB]), the goal the sampling scheme drew, and how often each
# candidate is drawn.

# %%
is_ulee = checkpoint is not None and checkpoint.config.method == "ulee"
if is_ulee:
    sample = inspection.curriculum_sample(checkpoint, num_envs=curriculum_envs)
    for e in range(curriculum_envs):
        inspection_views.curriculum_figure(sample, e)
        plt.show()
else:
    print("the curriculum belongs to ULEE runs; this is", who.ident["method"])

# %% [markdown]
# ## Is the Difficulty Predictor right?
# Goals drawn uniformly from the candidates, their d_hat against the failure rate over the last K episodes of a
# lifetime under them (the protocol the predictor is trained on), at batch 0 and at the inspected checkpoint.

# %%
if is_ulee:
    cals = {
        "batch 0": inspection.calibration(inspection.load_checkpoint(run_dir, 0), rounds=calibration_rounds),
        f"batch {checkpoint.step}": inspection.calibration(checkpoint, rounds=calibration_rounds),
    }
    for name, cal in cals.items():
        print(f"{name}: {len(cal.d_hat)} goals, mean |d_hat - d_tilde| = {cal.mean_abs_error:.3f}")
    inspection_views.calibration_figure(cals)
    plt.show()
    display(cals[f"batch {checkpoint.step}"].table)
