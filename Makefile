# cdpr-ti: `make demo` installs and runs the main job on embedded defaults (train one agent, evaluate it against
# the model-based baselines, write a Rerun recording and a PNG); `make test` installs and runs the tests.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# torch==2.13.0 resolves to the CPU build on the project machines. Elsewhere, for a CPU-only install,
# use TORCH_ARGS="--index-url https://download.pytorch.org/whl/cpu" (an unpinned torch pulls a multi-GB CUDA build).
TORCH_SPEC ?= torch==2.13.0
TORCH_ARGS ?=

.PHONY: install demo test bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_ARGS) "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

demo: install
	rm -rf runs/demo
	$(VENV)/bin/cdpr-ti train --target 0.8,0,0.75 --set training.stop_at_goal=true --set training.total_steps=1000000 -o runs/demo
	$(VENV)/bin/cdpr-ti evaluate runs/demo --rrd recordings/demo.rrd --png recordings/demo.png

# The fast suite, then the slow checks (a real small training end to end, lifecycle kills) as their own step.
test: install
	$(PY) -m pytest -q
	$(PY) -m pytest -q -m slow

bench: install
	$(PY) benchmarks/sim_throughput.py
	$(PY) benchmarks/evaluate_time.py

clean:
	rm -rf $(VENV) .pytest_cache
