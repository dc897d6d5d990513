# Two commands for a newcomer: `make demo` and `make test`. Both create .venv and install on first use.
PYTHON ?= python3
VENV   ?= .venv
# On this project's build machines a CPU wheel of torch 2.13.0 lies on disk; any other release pulls
# several GB of CUDA builds. Elsewhere: `make TORCH=torch demo` (pyproject.toml accepts torch>=2.2).
TORCH  ?= torch==2.13.0
BIN     = $(VENV)/bin
OUT    ?= runs/demo

.PHONY: demo test test-fast lint bench install clean

$(BIN)/.installed: pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH)"
	$(BIN)/pip install -q -e ".[dev]"
	$(BIN)/python -c "from controllers.registry import precompile; precompile()"  # numba's cache of the controllers' loops
	touch $@

install: $(BIN)/.installed

demo: $(BIN)/.installed
	$(BIN)/cosim run parking-6x4 --seed 1 --out $(OUT)

test: $(BIN)/.installed
	$(BIN)/ruff check cosim networks controllers tests bench
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

test-fast: $(BIN)/.installed  # the unit tier: every test not marked slow
	$(BIN)/python -m pytest -m "not slow" -q

bench: $(BIN)/.installed
	$(BIN)/python bench/lockstep.py

clean:
	rm -rf $(VENV) runs .cache
