# %% [markdown]
# # Difficulty Predictor calibration
# Is d_hat a predictor? At each chosen checkpoint of a ULEE run, goals are drawn uniformly from the goal search's
# candidates of fresh mu_unsup environments (the same environments at every checkpoint), each goal is lived for
# one lifetime of the checkpoint's Pre-trained Policy under the predictor's own protocol (its updates thrown
# away), and its realised difficulty d_tilde is set against the d_hat predicted before. The goals are written as
# calibration results (`ulee_core.calibration_results`), then drawn as a reliability diagram.

# %% tags=["parameters"]
run_dir = "runs/tiny/ulee-adversarial-bounded-f_counts-4rooms-small-seed0"  # a ULEE run directory
steps = []  # checkpoint batches ([]: the latest)
rounds = 1  # goals per checkpoint: rounds x the run's environments per batch
results_dir = "results"

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("calibration", globals())  # the injected values as its typed record

# %%
from pathlib import Path

import matplotlib.pyplot as plt

from ulee_core import calibration_results, figures, inspection
from ulee_core import runs as run_dirs

chosen = list(steps) or [run_dirs.checkpoint_steps(run_dir)[-1]]
path = inspection.calibrate_run(run_dir, chosen, results_dir, rounds)
path

# %%
df = calibration_results.read(path)
calibration_results.summary(df)

# %%
root = Path(results_dir) / df.preset.iloc[0]
fig = figures.render("predictor_calibration", root)  # every calibrated run of the preset, this one included
plt.show()
