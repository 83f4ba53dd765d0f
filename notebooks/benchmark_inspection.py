# %% [markdown]
# # Benchmark inspection
# Sample environments of the paper benchmarks (generated locally and deterministically from a seed), rendered at
# their initial state s0 (paper Fig. 1), then one benchmark in detail: its split, goals and rules.

# %% tags=["parameters"]
benchmark = "4rooms-small"  # the benchmark shown in detail: one of ulee_core.benchmarks.BENCHMARKS
figure_benchmarks = []  # Fig. 1's rows ([]: `benchmark` only); the plans draw all three paper benchmarks
figure_path = ""  # where Fig. 1 is written as PNG ("": shown only)
num_rulesets = 4000  # 1_000_000 for the paper's files (generated once, cached)
split_seed = 100  # the 90/10 mu_train / mu_eval split
num_show = 4  # environments to render per benchmark
seed = 0  # which environments are shown

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("benchmark_inspection", globals())  # the injected values as its typed record

# %%
import jax
import numpy as np
import pandas as pd

from ulee_core import benchmarks, inspection, inspection_views, rulesets
from ulee_core import envs as envs_lib

# %% [markdown]
# ## Fig. 1: environments of the benchmarks at s0

# %%
shown = figure_benchmarks or [benchmark]
samples = [inspection.sample_environments(b, num_show, seed, num_rulesets, split_seed) for b in shown]
what = f"Fig. 1: mu_eval environments at s0 ({num_rulesets:,} rulesets per benchmark, split seed {split_seed}, "
what += f"draw seed {seed})"
fig = inspection_views.environments_figure(samples, title=what)
if figure_path:
    print("wrote", inspection_views.save_figure(fig, figure_path))
fig

# %% [markdown]
# ## One benchmark in detail

# %%
spec = benchmarks.benchmark_spec(benchmark)
bench = envs_lib.load_benchmark(spec.benchmark, num=num_rulesets)
mu_train, mu_eval = envs_lib.split(bench, split_seed)
print(
    f"{spec.name}: {bench.num_rulesets():,} rulesets -> mu_train {mu_train.num_rulesets():,}, "
    f"mu_eval {mu_eval.num_rulesets():,}"
)

# %%
shown = envs_lib.sample_rulesets(mu_eval, jax.random.key(seed), num_show)  # the environments of Fig. 1's row

# %% [markdown]
# Goals and rules are xminigrid encodings: the first entry is the goal/rule type id, the rest its arguments
# (tiles as (tile, colour) pairs, positions). Padding rules are all zeros.

# %%
rows = []
for i in range(num_show):
    goal = np.asarray(shown.goal[i]).tolist()
    rules = [r.tolist() for r in np.asarray(shown.rules[i]) if np.any(r)]
    rows.append(
        dict(
            env=i,
            goal=goal,
            num_rules=len(rules),
            rules=rules,
            init_tiles=int(np.any(np.asarray(shown.init_tiles[i]) != 0, axis=-1).sum()),
        )
    )
pd.DataFrame(rows)

# %%
summary = rulesets.summary(rulesets.load_arrays(spec.benchmark, num=num_rulesets))
summary
