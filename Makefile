# Two entry points for a fresh machine: `make demo` and `make test`. Both create .venv when missing.
# torch 2.13.0 is installed first (a CPU wheel on this machine; a looser pin would fetch a CUDA build).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.hmdp-installed

.PHONY: demo test test-quick lint typecheck bench bench-check clean

$(STAMP): setup.cfg pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[chirl,gym,plot,roads,test,bench,dist]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hmdp solve taxi --size 5 --terminals 4 --flat
	$(BIN)/hmdp solve taxi --size 5 --terminals 4
	$(BIN)/hmdp solve taxi --size 10 --terminals 4 --slip 0.2
	$(BIN)/chirl train taxi --trajectories 64 --epochs 150 --method chirl --seed 0

lint: $(STAMP)
	$(BIN)/ruff check hmdp chirl tests benchmarks
	$(BIN)/ruff format --check hmdp chirl tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy

test: lint typecheck
	$(BIN)/python -m pytest -q --timeout=900

test-quick: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -x

bench: $(STAMP)
	$(BIN)/python benchmarks/solvers.py

# today's timings of every benchmark's quick configuration against docs/results/; exit 1 over 1.5x
bench-check: $(STAMP)
	$(BIN)/python benchmarks/check.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
