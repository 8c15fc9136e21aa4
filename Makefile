# Two commands on a fresh machine: `make run` and `make test`.
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= runs/main

.PHONY: setup run test test-slow reproduce clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The CPU wheel first, so the project's torch requirement is already met.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $@

setup: $(BIN)/.installed

run: setup
	# a second `make run` continues (or just re-reports) the runs already in $(OUT)
	$(BIN)/python -m recipes.threshold_mdp --out $(OUT) $$(test -d $(OUT) && echo --resume)

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	$(BIN)/python -m pytest -q -m slow

reproduce: setup
	$(BIN)/safe-cce reproduce --out runs/paper --jobs 2

clean:
	rm -rf $(VENV) runs
