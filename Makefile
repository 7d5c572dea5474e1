# vistad: two commands on a fresh machine.
#   make run    install (in .venv) and run the controller on the embedded simulated bench
#   make test   install with the test extra and run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: run test install bench clean phantoms

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

install: $(STAMP)

run: install
	mkdir -p out
	$(BIN)/vistad run --summary out/summary.json

test: install
	$(BIN)/python -m pytest

bench: install
	$(BIN)/python bench/loop_overhead.py

# regenerate the shipped helical-phantom twin and registration (etc/phantoms/)
phantoms: install
	$(BIN)/python -m vistad.sim.bench_files etc/phantoms

clean:
	rm -rf $(VENV) out artifacts .pytest_cache
