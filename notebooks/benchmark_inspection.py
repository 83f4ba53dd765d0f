# %% [markdown]
# # Benchmark inspection
# Sample environments of a paper benchmark (generated locally and deterministically from a seed), rendered at
# their initial state s0, with their goal and rules listed.

# %% tags=["parameters"]
benchmark = "4rooms-small"  # one of ulee_core.benchmarks.BENCHMARKS
num_rulesets = 4000  # 1_000_000 for the paper's files (generated once, cached)
split_seed = 100  # the 90/10 mu_train / mu_eval split
num_show = 4  # environments to render
seed = 0  # which environments are shown

# %%
import jax
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from xminigrid.rendering.rgb_render import render as rgb_render

from ulee_core import benchmarks, envs

spec = benchmarks.benchmark_spec(benchmark)
bench = envs.load_benchmark(spec.benchmark, num=num_rulesets)
mu_train, mu_eval = envs.split(bench, split_seed)
print(
    f"{spec.name}: {bench.num_rulesets():,} rulesets -> mu_train {mu_train.num_rulesets():,}, "
    f"mu_eval {mu_eval.num_rulesets():,}"
)

# %%
env = envs.LifetimeEnv.xland(benchmark)
rulesets = envs.sample_rulesets(mu_eval, jax.random.key(seed), num_show)
states = jax.vmap(env.reset)(rulesets, jax.random.split(jax.random.key(seed + 1), num_show))
fig, axes = plt.subplots(1, num_show, figsize=(3 * num_show, 3), squeeze=False)
for i, ax in enumerate(axes[0]):
    s = jax.tree.map(lambda x: x[i], states.timestep.state)
    ax.imshow(rgb_render(np.asarray(s.grid), s.agent, 5))
    ax.set_title(f"mu_eval env {i}")
    ax.axis("off")
plt.show()

# %% [markdown]
# Goals and rules are xminigrid encodings: the first entry is the goal/rule type id, the rest its arguments
# (tiles as (tile, colour) pairs, positions). Padding rules are all zeros.

# %%
rows = []
for i in range(num_show):
    goal = np.asarray(rulesets.goal[i]).tolist()
    rules = [r.tolist() for r in np.asarray(rulesets.rules[i]) if np.any(r)]
    rows.append(
        dict(
            env=i,
            goal=goal,
            num_rules=len(rules),
            rules=rules,
            init_tiles=int(np.any(np.asarray(rulesets.init_tiles[i]) != 0, axis=-1).sum()),
        )
    )
pd.DataFrame(rows)

# %%
summary = benchmarks.summary(benchmarks.load_arrays(spec.benchmark, num=num_rulesets))
summary
