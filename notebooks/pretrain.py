# %% [markdown]
# # Pre-training
# Trains one method on one benchmark and seed at a preset (resuming from the run directory if it exists),
# plots its per-batch metrics and, for the pre-training methods (ULEE, DIAYN), evaluates the pre-training curve
# (paper Fig. 3c) at every kept checkpoint.

# %% tags=["parameters"]
method = "ulee"  # a registry method: ulee | diayn | rl2 | ...
benchmark = "4rooms-small"
goal_mapping = "f_counts"
seed = 0
preset = "tiny"  # tiny | cpu | paper
overrides = {}  # e.g. {"ulee.sampling": "uniform"}
total_steps = 0  # 0: the preset's budget
keep_every = 1  # keep every n-th batch's checkpoint (evaluation points)
runs_dir = "runs"
results_dir = "results"
curve_runs = 16  # Fig. 3c: fresh mu_eval environments per evaluation point (paper 1024)
curve_episodes = 25  # episodes per environment (paper 25, mean of the last 5)
progress = True
devices = 0  # devices that split the environments (0: all; on a CPU host N > 1 makes N virtual CPU devices)
progress_log = ""  # set by the pipeline: a file for one line per training chunk, streamed to its terminal

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("pretrain", globals())  # the injected values as its typed record

# %%
from ulee_core import sharding

sharding.start_cpu_devices(devices)  # before any JAX backend starts (xminigrid starts them at import)

import matplotlib.pyplot as plt

from ulee_core import config, driver, evaluate, registry, results, training_results
from ulee_core import progress as progress_lib

progress_lib.use_log(progress_log)

sets = dict(overrides)
if total_steps:
    sets["total_steps"] = total_steps
if registry.method(method).pretraining:  # the goal mapping of self-imposed goals / skills
    sets["goal_mapping"] = goal_mapping
cfg = config.preset(method, preset, benchmark=benchmark, seed=seed, **sets)
run_dir = registry.run_path(runs_dir, preset, registry.run_dir_name(method, cfg.variant, goal_mapping, benchmark, seed))
print(run_dir, cfg.num_batches, "batches of", f"{cfg.steps_per_batch:,}", "steps")
metrics = driver.train(cfg, run_dir, progress=progress, keep_every=keep_every, devices=devices or None)
# the per-batch metrics as training results (run directories stay out of git; figures cite these)
print("wrote", evaluate.export_training(run_dir, results_dir))

# %%
names = {training_results.namespaced(c): c for c in metrics.columns if c not in training_results.INDEX}
shown = [
    "episodes/return",
    "episodes/success_rate",
    "curriculum/frac_goals_in_bounds",
    "predictor/heldout_mse",
    "skills/reward",
    "discriminator/loss",
    "ppo/entropy",
]
cols = [n for n in shown if n in names]
fig, axes = plt.subplots(1, len(cols), figsize=(3.2 * len(cols), 2.8), squeeze=False)
for ax, c in zip(axes[0], cols):
    ax.plot(metrics.train_steps, metrics[names[c]], marker="o")
    ax.set(title=c, xlabel="training steps")
fig.suptitle(f"{method} on {benchmark}, preset {preset}, seed {seed}")
fig.tight_layout()
plt.show()

# %%
written = []
if registry.method(cfg.method).pretraining:  # Fig. 3c (ULEE and DIAYN): a fresh mu_eval set per kept checkpoint
    written = evaluate.pretraining_curve(
        run_dir, results_dir, runs=curve_runs, episodes=curve_episodes, progress=progress, devices=devices or None
    )
curve = results.load(results_dir, protocol="pretrain", preset=preset, method=method, seed=seed) if written else None
written
