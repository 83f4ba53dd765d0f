# ulee-repro: `make test` runs the test suite, `make reproduce` runs the main job. Both create the virtual
# environment from environment.lock first if it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PRESET ?= cpu
export PYTHONHASHSEED := 0

.PHONY: venv test lint reproduce figures notebooks lab inspect bench lock clean-venv tensorboard

venv: $(VENV)/.installed

$(VENV)/.installed: environment.lock
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --require-hashes --no-deps -r environment.lock
	# make the repository importable (ulee_core) from the venv, notebooks' kernels included
	$(PY) -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'ulee_repo.pth').write_text('$(CURDIR)\n')"
	$(PY) -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (ulee-repro)" >/dev/null
	touch $@

# The layering contracts (import-linter, pyproject.toml) first: a back-import fails the suite in seconds.
# The suite runs in TEST_WORKERS processes (pytest-xdist), a test file per unit so that module fixtures are
# built once, costliest files first (tests/conftest.py); compiling dominates and is single-threaded, so 2
# workers use both cores of a 2-core machine.
TEST_WORKERS ?= 2
test: venv
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=10

lint: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

# Main job: every run of the preset as papermill notebooks (skipping finished ones), then every figure, scheduled
# by Snakemake (workflow/Snakefile; ulee_core.pipeline maps these options onto its own). JOBS=2 runs independent
# notebooks side by side; FORCE=1 reruns finished tasks; SNAKEMAKE="--profile profiles/slurm" submits every task
# to a SLURM cluster instead (docs/reference.md), SNAKEMAKE=--dry-run lists what would run.
JOBS ?= 1
reproduce: venv
	$(PY) -m ulee_core.pipeline --preset $(PRESET) --jobs $(JOBS) $(if $(FORCE),--force,) $(if $(SNAKEMAKE),-- $(SNAKEMAKE),)

# Re-render figures/$(PRESET)/ from results/$(PRESET)/ alone.
figures: venv
	$(PY) -m ulee_core.figures --results results --preset $(PRESET)

# Build notebooks/*.ipynb (outputs-free) from their jupytext py:percent sources, to open in JupyterLab.
notebooks: venv
	$(VENV)/bin/jupytext --to notebook --set-kernel python3 notebooks/*.py

lab: notebooks
	$(VENV)/bin/jupyter lab

# Watch training runs: every run under runs/ writes TensorBoard event files beside its metrics.parquet
# (<run>/tensorboard/); serve them on http://localhost:$(TB_PORT)
TB_PORT ?= 6006
tensorboard: venv
	$(VENV)/bin/tensorboard --logdir runs --host 127.0.0.1 --port $(TB_PORT)

# Watch an agent: inspect_run on the shipped cpu ULEE checkpoint (seed 0, 96 batches; or RUN=runs/cpu/<run>,
# RUN=results/cpu/checkpoints/<run>, RUN=random), its record and animation
# under runs/inspect/. STEP=-1 is the newest intact checkpoint.
RUN ?= results/cpu/checkpoints/ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0
STEP ?= -1
# papermill's API, not its CLI: the kernel's start-up warning ("running over TCP without encryption") stays out
export INSPECT = import sys, papermill as pm; from ulee_core import pipeline; \
  pm.execute_notebook(sys.argv[1], sys.argv[2], cwd=".", extra_arguments=pipeline.KERNEL_ARGUMENTS, \
  parameters=dict(run_dir=sys.argv[3], step=int(sys.argv[4]), animation=sys.argv[5]))
inspect: venv
	mkdir -p runs/inspect
	$(VENV)/bin/jupytext --to notebook --set-kernel python3 --output runs/inspect/inspect_run.ipynb notebooks/inspect_run.py
	$(PY) -c "$$INSPECT" runs/inspect/inspect_run.ipynb runs/inspect/inspect_run.out.ipynb $(RUN) $(STEP) \
	  runs/inspect/lifetime.gif

bench: venv
	$(PY) bench/generate_benchmarks.py
	$(PY) bench/env_steps.py
	$(PY) bench/train_speed.py --method rl2 --num-envs 64 --lifetime 5120
	$(PY) bench/train_speed.py --method ulee --num-envs 64 --lifetime 5120
	$(PY) bench/conv_grad.py
	$(PY) bench/eval_speed.py

# Regenerate environment.lock from requirements.in (needs `pip install uv`).
lock:
	uv pip compile --generate-hashes --python-version 3.11 --python-platform x86_64-unknown-linux-gnu \
	  requirements.in -o environment.lock

clean-venv:
	rm -rf $(VENV)
