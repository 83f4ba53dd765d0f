# %% [markdown]
# # Evaluation
# Runs evaluation protocols of the paper (exploration, fast adaptation, MiniGrid) for checkpoints of a run or for
# the random policy, writes their results through `ulee_core.results`, and plots them.

# %% tags=["parameters"]
checkpoint = "random"  # a training run directory, or "random"
steps = []  # checkpoint batches to evaluate, each in turn ([]: the latest); ignored for the random policy
seed = 0  # (random policy) the training seed whose evaluation environments are used
preset = "tiny"  # (random policy) preset label
benchmark = "4rooms-small"  # evaluation benchmark for the XLand protocols
protocols = ["exploration", "adaptation", "minigrid"]
sizes = {"exploration": [16, 20], "adaptation": [16, 30], "minigrid": [4, 3]}  # protocol -> [runs, episodes]
minigrid_envs = ["Empty-8x8", "DoorKey-5x5"]  # [] for all 14
num_rulesets = 0  # 0: the run's (random: 1M unless set)
results_dir = "results"
progress = True
devices = 0  # devices that split the environments (0: all; on a CPU host N > 1 makes N virtual CPU devices)

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("evaluate", globals())  # the injected values as its typed record

# %%
from ulee_core import sharding

sharding.start_cpu_devices(devices)  # before any JAX backend starts (xminigrid starts them at import)

import jax
import matplotlib.pyplot as plt

from ulee_core import evaluate, results

written, frames = [], {}
n_devices = devices or jax.device_count()  # recorded in each results file's metadata
for step in steps or [None]:  # checkpoint batches (None: the latest)
    if checkpoint == "random":
        who = evaluate.random_policy(seed, preset)
    else:
        who = evaluate.from_checkpoint(checkpoint, step)
    print(who.ident)
    for protocol in protocols:  # a results file that exists (e.g. a run continued further) is kept as it is
        runs, episodes = sizes[protocol]
        meta = dict(checkpoint=checkpoint, step=step, runs=runs, episodes=episodes, devices=n_devices)
        path = evaluate.evaluate_and_save(
            protocol,
            who,
            results_dir,
            meta,
            benchmark=benchmark,
            runs=runs,
            episodes=episodes,
            progress=progress,
            minigrid_envs=minigrid_envs or None,
            num_rulesets=num_rulesets or None,
            devices=devices or None,
        )
        written += [path] if path is not None else []
        frames[protocol] = results.read(evaluate.results_path(results_dir, who, protocol, benchmark))
written

# %%
fig, axes = plt.subplots(1, len(frames), figsize=(4 * len(frames), 3), squeeze=False)
for ax, (protocol, df) in zip(axes[0], frames.items()):
    if protocol == "exploration":
        ax.plot(range(1, df.episode.max() + 1), results.reached_curve(results.episodes_matrix(df, "success")))
        ax.set(ylabel="fraction reached")
    elif protocol == "adaptation":
        ax.plot(df.groupby("episode")["return"].mean())
        ax.set(ylabel="mean return")
    else:
        df.groupby("eval_benchmark")["return"].mean().plot.barh(ax=ax)
    ax.set(title=protocol, xlabel="episode" if protocol != "minigrid" else "mean return")
fig.suptitle(f"{who.ident['method']} ({who.ident['preset']}, seed {who.ident['seed']})")
fig.tight_layout()
plt.show()
