# vistad: two commands on a fresh machine.
#   make run    install (in .venv) and run the controller on the embedded simulated bench
#   make test   install with the test extra and run the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
HASH    = $(shell cat pyproject.toml | cksum | cut -d' ' -f1)
STAMP   = $(VENV)/.installed-run-$(HASH)
TSTAMP  = $(VENV)/.installed-test-$(HASH)

.PHONY: run test install bench clean phantoms

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# the daemon alone (light: no torch)
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	rm -f $(VENV)/.installed-run-*
	touch $(STAMP)

# the test extra plus the detector-training extra (the tests train a tiny model offline)
$(TSTAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,train,sweep]'
	rm -f $(VENV)/.installed-test-* $(VENV)/.installed-run-*
	touch $(TSTAMP) $(STAMP)

install: $(STAMP)

run: install
	mkdir -p out
	$(BIN)/vistad run --summary out/summary.json

test: $(TSTAMP)
	$(BIN)/python -m pytest

bench: $(TSTAMP)
	$(BIN)/python bench/loop_overhead.py

# regenerate the shipped phantom twins and registrations (etc/phantoms/)
phantoms: install
	$(BIN)/python -m vistad.sim.bench_files etc/phantoms

clean:
	rm -rf $(VENV) out artifacts .pytest_cache
