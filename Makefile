# Two commands set everything up on a fresh machine:
#   make demo   install into .venv, then collect → summarize on the small default config
#   make test   install into .venv, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RUN ?= runs/demo
SEED ?= 0

.PHONY: demo test lint bench e1 fixtures clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

# E1's mismatch: the nominal controller believes l_r = 0.5 on a plant with l_r = 1.0; the oracle
# controller knows the plant. Their LFBL losses bracket what a learner can close.
demo: $(BIN)/.installed
	$(BIN)/lfbl-collect bicycle --out $(RUN)/logs/nominal.mcap --episodes 200 --seed $(SEED)
	$(BIN)/lfbl-collect bicycle --out $(RUN)/logs/oracle.mcap --episodes 200 --seed $(SEED) --set model.l_r=1.0
	$(BIN)/lfbl-report $(RUN)/logs/nominal.mcap $(RUN)/logs/oracle.mcap --cache $(RUN)/cache

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_read.py
	$(BIN)/python benchmarks/bench_planner.py

# E1 baselines: one noise-free episode per controller (nominal: model l_r = 0.5; oracle: model = plant)
# and per way of following the plan; the report prints each tracking return.
E1_POLICIES := planner tracked receding receding-tracked
e1: $(BIN)/.installed
	@for policy in $(E1_POLICIES); do \
	  $(BIN)/lfbl-collect bicycle --quiet --policy $$policy --episodes 1 --out $(RUN)/e1/nominal-$$policy.mcap && \
	  $(BIN)/lfbl-collect bicycle --quiet --policy $$policy --episodes 1 --out $(RUN)/e1/oracle-$$policy.mcap --set model.l_r=1.0 \
	  || exit 1; done
	$(BIN)/lfbl-report $(addprefix $(RUN)/e1/,$(foreach p,$(E1_POLICIES),nominal-$(p).mcap oracle-$(p).mcap))

fixtures: $(BIN)/.installed
	$(BIN)/python tests/fixtures/make_fixtures.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
