# %% [markdown]
# # Figures
# Every paper figure and the MiniGrid table, rendered from `results/` only (`python -m ulee_core.figures`).

# %% tags=["parameters"]
results_dir = "results"
figures_dir = "figures"

# %%
from IPython.display import Image, Markdown, display

from ulee_core import figures

written = figures.render_all(results_dir, figures_dir)
for path in written:
    if path.suffix == ".png":
        display(Image(filename=str(path)))
    elif path.suffix == ".md":
        display(Markdown(path.read_text()))
