# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --upgrade pip >/dev/null
	$(BIN)/python -m pip install -e ".[test,dev]"
	touch $(STAMP)

demo: $(STAMP)
	rm -rf runs/demo
	$(BIN)/dancempc compare experiments/ccl_push.yaml --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check dancempc tests benchmarks
	$(BIN)/ruff format --check dancempc tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/mpc_step.py
	$(BIN)/python benchmarks/plant_throughput.py
	$(BIN)/python benchmarks/estimate_broad.py
	$(BIN)/python benchmarks/compare_ccl.py

clean:
	rm -rf $(VENV) runs .pytest_cache
