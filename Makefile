# Two commands set everything up on a fresh machine:
#   make demo   install into .venv, then collect → summarize on the small default config
#   make test   install into .venv, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RUN ?= runs/demo
SEED ?= 0

.PHONY: demo test lint bench fixtures clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

demo: $(BIN)/.installed
	$(BIN)/lfbl-collect bicycle --out $(RUN)/logs/bicycle.mcap --episodes 200 --seed $(SEED)
	$(BIN)/lfbl-report $(RUN)/logs/bicycle.mcap --cache $(RUN)/cache

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_read.py

fixtures: $(BIN)/.installed
	$(BIN)/python tests/fixtures/make_fixtures.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
