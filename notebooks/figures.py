# %% [markdown]
# # Figures
# Every paper figure and the MiniGrid table of one preset, rendered from its `results/<preset>/` alone
# (`python -m ulee_core.figures --preset cpu`).

# %% tags=["parameters"]
results_dir = "results"
preset = "cpu"  # tiny | cpu | paper: the figures of one preset, from its results only
figures_dir = ""  # "": figures/<preset>

# %%
from ulee_core import notebook_params

task_params = notebook_params.read_back("figures", globals())  # the injected values as its typed record

# %%
from IPython.display import Image, Markdown, display

from ulee_core import figures

written = figures.render_all(results_dir, figures_dir or None, preset=preset)
for path in written:
    if path.suffix == ".png":
        display(Image(filename=str(path)))
    elif path.suffix == ".md":
        display(Markdown(path.read_text()))
