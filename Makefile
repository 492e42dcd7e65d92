# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test fuzz lint bench clean

$(BIN)/python:
	@$(PYTHON) -m venv $(VENV) 2>/dev/null || python3 -m venv $(VENV)

# pip's output goes to .venv/install.log (shown only if the install fails). An editable install
# compiles nothing, so compileall writes dancempc's bytecode: every command then starts without
# recompiling its sources, even in a shell with PYTHONDONTWRITEBYTECODE set.
$(STAMP): pyproject.toml | $(BIN)/python
	@echo "installing dancempc and its dependencies into $(VENV) (log: $(VENV)/install.log)"
	@$(BIN)/python -m pip install --upgrade pip >$(VENV)/install.log 2>&1 \
		&& $(BIN)/python -m pip install -e ".[test,dev]" >>$(VENV)/install.log 2>&1 \
		&& $(BIN)/python -m compileall -q dancempc >>$(VENV)/install.log 2>&1 \
		|| { tail -n 30 $(VENV)/install.log; exit 1; }
	@# DAQP's C sources for the native DAQP call (solver.daqp_call); best effort: without them
	@# the daqp backend calls DAQP through its Python module (the same solutions)
	@$(BIN)/dancempc daqp-sources fetch >>$(VENV)/install.log 2>&1 \
		|| echo "note: DAQP's C sources could not be fetched; daqp_call auto uses daqp.Model"
	@touch $(STAMP)

demo: $(STAMP)
	@rm -rf runs/demo
	@$(BIN)/dancempc compare experiments/ccl_push.yaml --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

fuzz: $(STAMP)  # the property tests with fresh random examples (make test draws fixed ones)
	HYPOTHESIS_PROFILE=explore $(BIN)/python -m pytest -q -m "not slow" -k "not golden"

lint: $(STAMP)
	$(BIN)/ruff check dancempc tests benchmarks
	$(BIN)/ruff format --check dancempc tests benchmarks

bench: $(STAMP)  # runs every benchmark, regenerates docs/benchmarks.md and the README's block
	$(BIN)/python benchmarks/report.py
	$(BIN)/python benchmarks/estimate_broad.py

clean:
	rm -rf $(VENV) runs .pytest_cache
