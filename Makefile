# `make demo` and `make test` each create .venv and install everything they need.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_DATA := data/demo

.PHONY: install demo test bench-synth bench-loader clean

$(STAMP): requirements.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

install: $(STAMP)

# The main job. For now: the synthetic dataset (generated once, reused on a re-run), its planning
# infos (rebuilt only when stale) and a summary.
demo: $(STAMP)
	@if [ ! -f $(DEMO_DATA)/echop_synth.json ]; then \
		$(VENV)/bin/echop synth --out $(DEMO_DATA) --scenes 8 --seed 0 --overwrite; \
	else echo "reusing $(DEMO_DATA) (delete it to regenerate)"; fi
	$(VENV)/bin/echop prepare --dataroot $(DEMO_DATA) --version v1.0-synth --out data/infos/demo_{split}.pkl
	$(PY) -m benchmarks.bench_synth --summary $(DEMO_DATA)

test: $(STAMP)
	$(PY) -m pytest -q

bench-synth: $(STAMP)
	$(PY) -m benchmarks.bench_synth

bench-loader: $(STAMP)
	$(PY) -m benchmarks.bench_loader

clean:
	rm -rf $(VENV) data runs
