# ulee-repro: `make test` runs the test suite, `make reproduce` runs the main job. Both create the virtual
# environment from environment.lock first if it is missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PRESET ?= cpu
export PYTHONHASHSEED := 0

.PHONY: venv test reproduce figures bench lock clean-venv

venv: $(VENV)/.installed

$(VENV)/.installed: environment.lock
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --require-hashes --no-deps -r environment.lock
	# make the repository importable (ulee_core) from the venv, notebooks' kernels included
	$(PY) -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'ulee_repo.pth').write_text('$(CURDIR)\n')"
	$(PY) -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (ulee-repro)" >/dev/null
	touch $@

test: venv
	$(PY) -m pytest

# Main job. Until the reproduction pipeline lands (step 6) it renders the benchmark summary.
reproduce: venv
	$(PY) -m ulee_core.benchmarks summary

bench: venv
	$(PY) bench/generate_benchmarks.py
	$(PY) bench/env_steps.py

# Regenerate environment.lock from requirements.in (needs `pip install uv`).
lock:
	uv pip compile --generate-hashes --python-version 3.11 --python-platform x86_64-unknown-linux-gnu \
	  requirements.in -o environment.lock

clean-venv:
	rm -rf $(VENV)
