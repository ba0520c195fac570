# Two commands set everything up on a fresh machine:
#   make demo   install into .venv, then collect → summarize on the small default config
#   make test   install into .venv, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RUN ?= runs/demo
SEED ?= 0

.PHONY: demo test lint bench e1 e2 fixtures clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

# The main job on a small default config: collect exploration data on E1's mismatch (the nominal
# controller believes l_r = 0.5 on a plant with l_r = 1.0), learn the correction by least squares
# and by offline SAC, then replay nominal, learned and oracle controllers and write the report.
SAC_STEPS ?= 3000
demo: $(BIN)/.installed
	$(BIN)/lfbl-collect bicycle --out $(RUN)/logs/train.mcap --episodes 200 --seed $(SEED) \
	  --set exploration.input_noise=[0.3,0.6]
	$(BIN)/lfbl-learn lstsq --log $(RUN)/logs/train.mcap --out $(RUN)/learn/lstsq --set seed=$(SEED)
	$(BIN)/lfbl-learn sac --log $(RUN)/logs/train.mcap --out $(RUN)/learn/sac-offline --seed $(SEED) \
	  --steps $(SAC_STEPS)
	$(BIN)/lfbl-report $(RUN)

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_read.py
	$(BIN)/python benchmarks/bench_planner.py
	$(BIN)/python benchmarks/bench_carracing.py
	$(BIN)/python benchmarks/bench_report.py
	$(BIN)/python benchmarks/bench_learners.py

# E2: CarRacing random-hold data (70 tracks, over 5,000 usable holds) and the preprocessing net.
E2 ?= runs/e2
e2: $(BIN)/.installed
	$(BIN)/lfbl-collect carracing --out $(E2)/logs/carracing.mcap --seed $(SEED)
	$(BIN)/lfbl-learn preprocess --log $(E2)/logs/carracing.mcap --out $(E2)/learn/preprocess --set seed=$(SEED)
	$(BIN)/lfbl-report $(E2)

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
