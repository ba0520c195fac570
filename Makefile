# Two commands set everything up on a fresh machine:
#   make demo   install into .venv, then collect → summarize on the small default config
#   make test   install into .venv, then run the test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
RUN ?= runs/demo
SEED ?= 0

.PHONY: demo test test-fast lint bench e1 e2 e3 recorded tyres tyre-bags tyres-rank real-car sweep-e1 fixtures clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $@

# The tests also cover the optional Ray Tune sweep engine, so they install that extra too.
$(BIN)/.installed-ray: $(BIN)/.installed
	$(BIN)/pip install --quiet -e ".[dev,ray]"
	touch $@

# Each target owns its run folder and replaces its logs when run again (--overwrite).
# The main job on a small default config: collect exploration data on E1's mismatch (the nominal
# controller believes l_r = 0.5 on a plant with l_r = 1.0), learn the correction by least squares,
# by offline SAC and by direct LFBL, then replay nominal, learned and oracle controllers and write
# the report.
SAC_STEPS ?= 3000
demo: $(BIN)/.installed
	$(BIN)/lfbl-collect bicycle --overwrite --out $(RUN)/logs/train.mcap --episodes 200 --seed $(SEED) \
	  --set exploration.input_noise=[0.3,0.6]
	$(BIN)/lfbl-learn lstsq --overwrite --log $(RUN)/logs/train.mcap --out $(RUN)/learn/lstsq --set seed=$(SEED)
	$(BIN)/lfbl-learn sac --overwrite --log $(RUN)/logs/train.mcap --out $(RUN)/learn/sac-offline --seed $(SEED) \
	  --steps $(SAC_STEPS)
	$(BIN)/lfbl-learn direct --overwrite --log $(RUN)/logs/train.mcap --out $(RUN)/learn/direct --seed $(SEED) --quiet
	$(BIN)/lfbl-report $(RUN)

# Two worker processes (pytest-xdist; CI has two cores); the Ray tests share one (their xdist_group),
# so a single Ray runs at a time.
test: $(BIN)/.installed-ray
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

# The edit–run loop: everything but the tests marked slow (CarRacing drives, sweeps, corpora).
test-fast: $(BIN)/.installed
	$(BIN)/python -m pytest -q -m "not slow" -n 2

lint: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/bench_collect.py
	$(BIN)/python benchmarks/bench_read.py
	$(BIN)/python benchmarks/bench_step_encoding.py
	$(BIN)/python benchmarks/bench_planner.py
	$(BIN)/python benchmarks/bench_carracing.py
	$(BIN)/python benchmarks/bench_drivers.py
	$(BIN)/python benchmarks/bench_report.py
	$(BIN)/python benchmarks/bench_learners.py
	$(BIN)/python benchmarks/bench_threads.py
	$(BIN)/python benchmarks/bench_import.py
	$(BIN)/python benchmarks/bench_tyre_plant.py
	$(BIN)/python benchmarks/bench_law.py

# E2: CarRacing random-hold data (70 tracks, over 5,000 usable holds) and the preprocessing net.
E2 ?= runs/e2
e2: $(BIN)/.installed
	$(BIN)/lfbl-collect carracing --overwrite --out $(E2)/logs/carracing.mcap --seed $(SEED)
	$(BIN)/lfbl-learn preprocess --overwrite --log $(E2)/logs/carracing.mcap --out $(E2)/learn/preprocess --set seed=$(SEED)
	$(BIN)/lfbl-report $(E2)

# E3: the full stack on CarRacing. (1) A preprocessing net on holds that speed up on average (pedal
# up to 0.8, brake up to 0.6), then fitted again with random pedal holds the stack drives at its own
# speeds (pedal_holds); (2) stack episodes with exploration on v and u on training tracks; (3) least
# squares, offline SAC and direct LFBL on them; (4) one more round: collect under the SAC correction,
# learn SAC again on those logs; (5) choose one offline before any drive (lfbl-learn choose: the
# lowest 25-step open-loop error among laws that do not feed back on their actuators); (6) drive
# every controller (and direct at half weight) on 10 track seeds used nowhere else (1000-1009), and
# the pursuit baseline, and report scores, paths, speeds, the gap to the limit, per-step LFBL loss
# and each controller's offline scores beside its drive.
E3 ?= runs/e3
E3_EVAL ?= 1000-1009
E3_STACK := --policy stack --preprocess $(E3)/learn/preprocess --workers 2 --quiet --overwrite
E3_EXPLORE := $(E3_STACK) --episodes 40 --set exploration=5.0 --set "input_noise=[10.0,0.3]"
# Least squares on CarRacing: the bicycle's V·sin β feature (of the commanded slip) hurts the fit there.
E3_LSTSQ := --set 'features=["one","V","cos_theta","sin_theta"]'
# E3's SAC keeps the 64×64 networks its documented results were measured with (docs/experiments/e3-stack.md).
E3_SAC := --steps 5000 --set "problem.residual_scale=[10.0,0.5]" --set problem.reward_scale=10.0 \
  --set "hidden_units=[64,64]" --quiet
e3: $(BIN)/.installed
	$(BIN)/lfbl-collect carracing --overwrite --out $(E3)/logs/holds --workers 2 --seed 1 --quiet \
	  --set pedal_max=0.8 --set brake_max=0.6
	$(BIN)/lfbl-learn preprocess --overwrite --log $(E3)/logs/holds --out $(E3)/learn/preprocess-holds
	$(BIN)/lfbl-collect carracing --policy stack --preprocess $(E3)/learn/preprocess-holds --workers 2 --quiet \
	  --overwrite --episodes 100 --seed 5 --set pedal_holds=0.3 --set pedal_max=0.8 --set brake_max=0.6 \
	  --out $(E3)/logs/pedal
	$(BIN)/lfbl-learn preprocess --overwrite --log $(E3)/logs/holds $(E3)/logs/pedal --out $(E3)/learn/preprocess
	$(BIN)/lfbl-collect carracing $(E3_EXPLORE) --seed 2 --out $(E3)/logs/stack-nominal
	$(BIN)/lfbl-learn lstsq --overwrite --log $(E3)/logs/stack-nominal --out $(E3)/learn/lstsq $(E3_LSTSQ)
	$(BIN)/lfbl-learn sac --overwrite --log $(E3)/logs/stack-nominal --out $(E3)/learn/sac --seed 0 $(E3_SAC)
	$(BIN)/lfbl-learn direct --overwrite --log $(E3)/logs/stack-nominal --out $(E3)/learn/direct --seed 0 --quiet
	$(BIN)/lfbl-collect carracing $(E3_EXPLORE) --seed 3 --controller $(E3)/learn/sac --out $(E3)/logs/stack-sac
	$(BIN)/lfbl-learn sac --overwrite --log $(E3)/logs/stack-sac --out $(E3)/learn/sac-round2 --seed 0 $(E3_SAC)
	$(BIN)/lfbl-learn choose --log $(E3)/logs/stack-nominal --candidates $(E3)/learn/lstsq $(E3)/learn/sac \
	  $(E3)/learn/direct $(E3)/learn/sac-round2 | tee $(E3)/learn/choice.txt
	@for c in nominal lstsq sac sac-round2 direct; do \
	  $(BIN)/lfbl-collect carracing $(E3_STACK) --track-seeds $(E3_EVAL) --out $(E3)/eval/$$c \
	    $$( [ $$c = nominal ] || echo --controller $(E3)/learn/$$c ) && \
	  echo "drove $(E3_EVAL) with $$c" || exit 1; done
	$(BIN)/lfbl-collect carracing $(E3_STACK) --track-seeds $(E3_EVAL) --out $(E3)/eval/direct-w0.5 \
	  --controller $(E3)/learn/direct --set correction_weight=0.5
	$(BIN)/lfbl-collect carracing --policy pursuit --workers 2 --quiet --overwrite --track-seeds $(E3_EVAL) \
	  --out $(E3)/eval/pursuit
	$(BIN)/lfbl-report $(E3)

# A recorded car: a synthetic drive (the bicycle with l_r 1.4 against the mapping's 1.0, an acceleration
# gain and drag) written as a ROS 2 bag and a CSV, imported from the bag, learned from, reported offline.
REC ?= runs/recorded
recorded: $(BIN)/.installed
	rm -rf $(REC)/source
	$(BIN)/python -m collectors.recorded.synthetic $(REC)/source --seed $(SEED)
	$(BIN)/lfbl-import ros2 $(REC)/source/drive_bag --map examples/import/ros2_odometry_ackermann.toml \
	  --out $(REC)/logs/drive.mcap --overwrite
	$(BIN)/lfbl-learn lstsq --overwrite --log $(REC)/logs/drive.mcap --out $(REC)/learn/lstsq --set seed=$(SEED)
	$(BIN)/lfbl-learn sac --overwrite --log $(REC)/logs/drive.mcap --out $(REC)/learn/sac-offline --seed $(SEED) \
	  --steps $(SAC_STEPS) --quiet
	$(BIN)/lfbl-learn direct --overwrite --log $(REC)/logs/drive.mcap --out $(REC)/learn/direct --seed $(SEED) --quiet
	$(BIN)/lfbl-report $(REC)

# A car with real tyres (CommonRoad's single-track model of a BMW 320i: Pacejka tyres, load transfer,
# wheel dynamics), recorded as a real car records it: 16 drives written as ROS 2 bags (odometry, a
# biased IMU, Ackermann commands, jittered stamps, a dropout), each imported through the car's own
# geometry, learned from as one folder by every learner at its defaults, scored offline and one chosen
# before any drive (lfbl-learn choose); every law exported as an ONNX graph and driven through
# onnxruntime around LAPS unseen roads (seeds from LAPS_SEED) at 50–100 % of the tyres' grip.
TYRES ?= runs/tyres
# the tyre model that drives the car, recorded and on its laps: std (single-track) or mb (multi-body)
TYRE_MODEL ?= std
LAPS ?= 20
LAPS_SEED ?= 33000
TYRE_LEARNERS = lstsq sac-offline direct
tyres: $(BIN)/.installed
	rm -rf $(TYRES)/laws
	@$(MAKE) --no-print-directory tyre-bags BAGS=$(TYRES) BAGS_SEED=$(SEED) BAGS_SET="--set model=$(TYRE_MODEL)"
	$(BIN)/lfbl-learn lstsq --overwrite --log $(TYRES)/logs/drives --out $(TYRES)/learn/lstsq --set seed=$(SEED)
	$(BIN)/lfbl-learn sac --overwrite --log $(TYRES)/logs/drives --out $(TYRES)/learn/sac-offline --seed $(SEED) \
	  --steps $(SAC_STEPS) --quiet
	$(BIN)/lfbl-learn direct --overwrite --log $(TYRES)/logs/drives --out $(TYRES)/learn/direct --seed $(SEED) --quiet
	$(BIN)/lfbl-learn choose --log $(TYRES)/logs/drives --out $(TYRES)/learn/choice.json \
	  --candidates $(addprefix $(TYRES)/learn/,$(TYRE_LEARNERS))
	$(BIN)/lfbl-learn law --log $(TYRES)/logs/drives --out $(TYRES)/laws/nominal.onnx
	@for name in $(TYRE_LEARNERS); do \
	  $(BIN)/lfbl-learn law --log $(TYRES)/logs/drives --controller $(TYRES)/learn/$$name \
	    --out $(TYRES)/laws/$$name.onnx || exit 1; done
	@# what the recording and the import lose: direct learned from the simulator's own states, driven beside
	$(BIN)/lfbl-learn direct --overwrite --log $(TYRES)/source/direct --out $(TYRES)/learn/direct-simulator \
	  --seed $(SEED) --quiet
	$(BIN)/lfbl-learn law --log $(TYRES)/source/direct --controller $(TYRES)/learn/direct-simulator \
	  --out $(TYRES)/laws/direct-simulator.onnx
	$(BIN)/python -m analysis.tyre_laps_report $(TYRES) --tracks $(LAPS) --seed $(LAPS_SEED) --model $(TYRE_MODEL)
	$(BIN)/lfbl-report $(TYRES)

# One collection of tyre-car drives (lfbl-collect tyre, settings BAGS_SET) in BAGS/source, each bag
# imported through its own mapping into BAGS/logs/drives.
tyre-bags: $(BIN)/.installed
	rm -rf $(BAGS)/source
	$(BIN)/lfbl-collect tyre --out $(BAGS)/source --seed $(BAGS_SEED) $(BAGS_SET)
	@for bag in $(BAGS)/source/car_*; do \
	  $(BIN)/lfbl-import ros2 $$bag --map $(BAGS)/source/import.toml \
	    --out $(BAGS)/logs/drives/$$(basename $$bag).mcap --overwrite || exit 1; done

# How far lfbl-learn choose ranks many laws of the tyre car as they drive (issue #38's study on this
# plant): 13 corrections (learners, seeds, settings, half the drives, gentler exploration) fitted,
# scored and chosen among before any drive, then every law driven once around LAPS unseen roads.
# About 45 min on 2 cores; docs/experiments/tyres.md ("Fourteen laws").
RANK ?= runs/tyres-rank
RANK_SEED ?= 13
RANK_LAPS_SEED ?= 45000
RANK_LAWS = lstsq direct direct-s1 direct-s2 direct-g07 direct-g25 direct-linear direct-nominal-gains \
  direct-simulator direct-half direct-gentle sac-offline sac-s1
DIRECT = $(BIN)/lfbl-learn direct --overwrite --quiet
tyres-rank: $(BIN)/.installed
	@$(MAKE) --no-print-directory tyre-bags BAGS=$(RANK) BAGS_SEED=$(RANK_SEED)
	@$(MAKE) --no-print-directory tyre-bags BAGS=$(RANK)/half BAGS_SEED=$$(($(RANK_SEED) + 1)) BAGS_SET="--set cars=8"
	@$(MAKE) --no-print-directory tyre-bags BAGS=$(RANK)/gentle BAGS_SEED=$$(($(RANK_SEED) + 2)) \
	  BAGS_SET="--set peak_lateral=5.5"
	$(BIN)/lfbl-learn lstsq --overwrite --log $(RANK)/logs/drives --out $(RANK)/learn/lstsq --set seed=0
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct --seed 0
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-s1 --seed 1
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-s2 --seed 2
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-g07 --seed 0 --set gain_range=0.7
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-g25 --seed 0 --set gain_range=2.5
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-linear --seed 0 --set model=linear
	$(DIRECT) --log $(RANK)/logs/drives --out $(RANK)/learn/direct-nominal-gains --seed 0 --set gains=nominal
	$(DIRECT) --log $(RANK)/source/direct --out $(RANK)/learn/direct-simulator --seed 0
	$(DIRECT) --log $(RANK)/half/logs/drives --out $(RANK)/learn/direct-half --seed 0
	$(DIRECT) --log $(RANK)/gentle/logs/drives --out $(RANK)/learn/direct-gentle --seed 0
	$(BIN)/lfbl-learn sac --overwrite --quiet --log $(RANK)/logs/drives --out $(RANK)/learn/sac-offline --seed 0 \
	  --steps $(SAC_STEPS)
	$(BIN)/lfbl-learn sac --overwrite --quiet --log $(RANK)/logs/drives --out $(RANK)/learn/sac-s1 --seed 1 \
	  --steps $(SAC_STEPS)
	$(BIN)/lfbl-learn choose --log $(RANK)/logs/drives --out $(RANK)/learn/choice.json \
	  --candidates $(addprefix $(RANK)/learn/,$(RANK_LAWS))
	rm -rf $(RANK)/laws
	$(BIN)/lfbl-learn law --log $(RANK)/logs/drives --out $(RANK)/laws/nominal.onnx
	@for name in $(RANK_LAWS); do \
	  log=$(RANK)/logs/drives; [ $$name = direct-simulator ] && log=$(RANK)/source/direct; \
	  $(BIN)/lfbl-learn law --log $$log --controller $(RANK)/learn/$$name --out $(RANK)/laws/$$name.onnx \
	    || exit 1; done
	$(BIN)/python -m analysis.tyre_laps_report $(RANK) --tracks $(LAPS) --seed $(RANK_LAPS_SEED)

# Real racecar logs: the Indy Autonomous Challenge Dallara AV-21 CSVs of the public repository
# linklab-uva/deep-dynamics (GPL-3.0, not in this project). REAL_DATA names its deep_dynamics/data
# folder; each log is imported, learned from by every learner at its defaults, and reported offline.
REAL ?= runs/real
REAL_LOGS ?= LVMS_23_01_04_B Putnam_park2023_run4_2
real-car: $(BIN)/.installed
	@[ -n "$(REAL_DATA)" ] || { echo "make real-car needs REAL_DATA=DIR, the deep_dynamics/data folder of a clone of linklab-uva/deep-dynamics"; exit 2; }
	@for name in $(REAL_LOGS); do \
	  run=$(REAL)/$$name && \
	  $(BIN)/lfbl-import csv $(REAL_DATA)/$$name.csv --map examples/import/iac_dallara_csv.toml \
	    --out $$run/logs/drive.mcap --overwrite $(REAL_IMPORT) && \
	  $(BIN)/lfbl-learn lstsq --overwrite --log $$run/logs/drive.mcap --out $$run/learn/lstsq --set seed=$(SEED) && \
	  $(BIN)/lfbl-learn sac --overwrite --log $$run/logs/drive.mcap --out $$run/learn/sac-offline --seed $(SEED) --quiet && \
	  $(BIN)/lfbl-learn direct --overwrite --log $$run/logs/drive.mcap --out $$run/learn/direct --seed $(SEED) --quiet && \
	  $(BIN)/lfbl-report $$run || exit 1; done

# Seed robustness of the E1 learners (README table): 5 seeds each, on the demo's training log.
sweep-e1: $(BIN)/.installed
	@[ -f $(RUN)/logs/train.mcap ] || $(MAKE) demo
	$(BIN)/lfbl-learn sweep --config sweeps/e1-lstsq-seeds.toml --out runs/sweeps/e1-lstsq --quiet
	$(BIN)/lfbl-learn sweep --config sweeps/e1-sac-seeds.toml --out runs/sweeps/e1-sac --quiet
	$(BIN)/lfbl-report runs/sweeps/e1-lstsq runs/sweeps/e1-sac

# E1 baselines: one noise-free episode per controller (nominal: model l_r = 0.5; oracle: model = plant)
# and per way of following the plan; the report prints each tracking return.
E1_POLICIES := planner tracked receding receding-tracked
e1: $(BIN)/.installed
	@for policy in $(E1_POLICIES); do \
	  $(BIN)/lfbl-collect bicycle --quiet --overwrite --policy $$policy --episodes 1 --out $(RUN)/e1/nominal-$$policy.mcap && \
	  $(BIN)/lfbl-collect bicycle --quiet --overwrite --policy $$policy --episodes 1 --out $(RUN)/e1/oracle-$$policy.mcap --set model.l_r=1.0 \
	  || exit 1; done
	$(BIN)/lfbl-report $(addprefix $(RUN)/e1/,$(foreach p,$(E1_POLICIES),nominal-$(p).mcap oracle-$(p).mcap))

fixtures: $(BIN)/.installed
	$(BIN)/python tests/fixtures/make_fixtures.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
