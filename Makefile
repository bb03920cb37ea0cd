# `make demo` and `make test` each create .venv and install everything they need.
PYTHON ?= python3
# test workers (pytest-xdist), the CPU's cores shared among them (tests/conftest.py)
TEST_WORKERS ?= 2
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo readme-results test bench-synth bench-loader perf-page clean

$(STAMP): requirements.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

install: $(STAMP)

# The main job (echop/demo.py): the synthetic dataset (generated once, reused on a re-run), SSR and EchoP
# trained with the same budget and seed, both evaluated with the constant-velocity baseline, figures and
# runs/demo/report.md. Ctrl-C and run it again: finished stages are reused, training resumes.
demo: $(STAMP)
	$(VENV)/bin/echop demo

# Copy the demo's results table and a figure into the README (after `make demo`).
readme-results: $(STAMP)
	$(VENV)/bin/echop report --run runs/demo --readme README.md --figure docs/figures/demo.png

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS)

bench-synth: $(STAMP)
	$(PY) -m benchmarks.bench_synth

bench-loader: $(STAMP)
	$(PY) -m benchmarks.bench_loader

# docs/performance.md's tables from the benchmarks' runs/bench/*.json (each benchmark writes its own)
perf-page: $(STAMP)
	$(PY) -m benchmarks.perf_page

clean:
	rm -rf $(VENV) data runs
