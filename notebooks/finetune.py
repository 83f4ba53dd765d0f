# %% [markdown]
# # Fine-tuning
# Fig. 4 (`kind="fixed"`): PPO / RND from scratch, or ULEE / DIAYN initialisations, trained on the seed's fixed
# task set from mu_eval. Fig. 5 (`kind="meta"`): RL² from scratch or from a ULEE checkpoint on fresh mu_train
# lifetimes. Every kept checkpoint (from batch 0), or the `eval_steps` ones, is evaluated and written through
# `ulee_core.results`, keyed by the pre-training checkpoint it started from (`init_steps`).

# %% tags=["parameters"]
kind = "fixed"  # fixed | meta
method = "ppo"  # fixed: ppo | rnd | finetune_meta | finetune_diayn; meta: rl2
init_from = ""  # pre-trained run directory (finetune_*; rl2 for meta fine-tuning from ULEE)
init_step = -1  # batch of init_from's checkpoint to start from (-1: its latest)
benchmark = "4rooms-small"
seed = 0
preset = "tiny"
overrides = {}
total_steps = 0  # 0: the preset's budget
keep_every = 1
eval_steps = []  # batches evaluated ([]: every kept checkpoint, from batch 0)
runs_dir = "runs"
results_dir = "results"
eval_runs = 4  # fixed: the task-set size, i.e. fixed_tasks; meta: fresh mu_eval environments
eval_episodes = 30  # fixed 30 (last 10); meta 25 (last 5)
progress = True
devices = 0  # devices that split the environments (0: all; on a CPU host N > 1 makes N virtual CPU devices)
progress_log = ""  # set by the pipeline: a file for one line per training chunk, streamed to its terminal

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("finetune", globals())  # the injected values as its typed record

# %%
from ulee_core import sharding

sharding.start_cpu_devices(devices)  # before any JAX backend starts (xminigrid starts them at import)

import jax
import matplotlib.pyplot as plt

from ulee_core import config, driver, evaluate, registry, results
from ulee_core import progress as progress_lib
from ulee_core import runs as run_dirs

progress_lib.use_log(progress_log)

sets = dict(overrides)
if total_steps:
    sets["total_steps"] = total_steps
if init_from:
    sets["init_from"] = init_from
if init_step >= 0:
    sets["init_step"] = init_step
if kind == "fixed":
    sets["fixed_tasks"] = eval_runs
cfg = config.preset(method, preset, benchmark=benchmark, seed=seed, **sets)
run_dir = registry.run_path(
    runs_dir, preset, registry.finetune_dir_name(kind, method, init_from, init_step, benchmark, seed)
)
metrics = driver.train(cfg, run_dir, progress=progress, keep_every=keep_every, devices=devices or None)

# %%
protocol = "finetune" if kind == "fixed" else "meta_finetune"
written = []
kept = run_dirs.checkpoint_steps(run_dir)
missing = sorted(set(eval_steps) - set(kept))
if missing:
    raise ValueError(f"eval_steps {missing} are not kept checkpoints of {run_dir} (kept: {kept})")
for step in eval_steps or kept:  # a checkpoint evaluated already (a run continued further) is kept as it is
    who = evaluate.from_checkpoint(run_dir, step)
    meta = dict(run_dir=str(run_dir), step=step, devices=devices or jax.device_count())
    sizes = dict(runs=eval_runs, episodes=eval_episodes, progress=progress, devices=devices or None)
    written.append(evaluate.evaluate_and_save(protocol, who, results_dir, meta, **sizes))
written = [p for p in written if p is not None]
written

# %%
sel = results.load(results_dir, protocol=protocol, preset=preset, method=who.ident["method"], seed=seed)
sel = sel[sel.benchmark == benchmark]
k = min(evaluate.PROTOCOLS[protocol].last_k, eval_episodes)
last = results.per_env_last_k(sel, k, ["train_steps"]).groupby("train_steps")["return"]
curve = last.agg(["mean", lambda x: x.quantile(0.4), lambda x: x.quantile(0.2)])
curve.columns = ["mean", "p40", "p20"]
curve.plot(marker="o", title=f"{protocol}: {who.ident['method']} ({preset}, seed {seed})")
plt.show()
curve
