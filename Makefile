# mbb-suite: every target sets itself up (creates .venv and installs the package) first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: setup test test-slow demo bench clean strips figures fig2 fig3 fig4 fig5 fig6 fig7 table1 ablations arenas

# Paper targets: `make fig2` runs the paper's budget (300K steps x 5 seeds) into results/;
# QUICK=1 runs the same pipeline at a tiny budget into results/quick; TIMESTEPS=, SEEDS= and
# WORKERS= override the budget and the parallel cells; RESULTS= the results root. The figures use the v1
# tasks and the `paper` protocol (the reference code's training machinery): PROTOCOL=fair and V0=1 switch;
# TASKS=car (comma-separated) runs only those panels of a target with several tasks (fig2, table1, fig4, fig7),
# into RESULTS/figures/NAME_TASKS.* (e.g. fig4_car.png): the whole figure is not overwritten.
# OPTIONS="forced_reset=fresh" (space-separated KEY=VALUE) flips protocol options on top of PROTOCOL, into
# NAME[_TASKS]_KEY-VALUE.* (e.g. fig4_car_forced_reset-fresh.png). ENGINE=batched trains each arm's PPO seeds
# as one batch per worker (PPO and TD3; BATCH= seeds at most, default 10; fig6 stays on SB3), into NAME_..._batched.*.
RESULTS ?= $(if $(QUICK),results/quick,results)
FIGURE_ARGS = --results $(RESULTS) $(if $(QUICK),--quick) $(if $(TIMESTEPS),--timesteps $(TIMESTEPS)) \
	$(if $(SEEDS),--seeds $(SEEDS)) $(if $(WORKERS),--workers $(WORKERS)) \
	$(if $(PROTOCOL),--protocol $(PROTOCOL)) $(if $(V0),--v0) $(if $(TASKS),--tasks $(TASKS)) \
	$(foreach o,$(OPTIONS),--option $(o)) $(if $(ENGINE),--engine $(ENGINE)) $(if $(BATCH),--batch $(BATCH))

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

setup: $(VENV)/.installed

# make test: the fast tests on every core (pytest-xdist; TEST_WORKERS=1 for one worker, 0 for none); each
# worker has its own data folder and working directory (tests/conftest.py). make test-slow: one process.
TEST_WORKERS ?= auto
test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

test-slow: setup
	$(PY) -m pytest -q -m slow

demo: setup
	$(VENV)/bin/mbb-suite demo --out runs/demo

fig2 fig3 fig4 fig5 fig6 fig7 table1: setup
	$(VENV)/bin/mbb-suite figure $@ $(FIGURE_ARGS)

# The ablation study (baselines/ablations.toml): cells in $(RESULTS)/ablations/, the table and figure in
# $(RESULTS)/figures/ablations.{csv,md,png}; QUICK=1 runs every item at one seed and 512 steps (results/quick).
ablations: setup
	$(VENV)/bin/mbb-suite ablations --results $(RESULTS) $(if $(QUICK),--quick) \
		$(if $(TIMESTEPS),--timesteps $(TIMESTEPS)) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(WORKERS),--workers $(WORKERS)) \
		$(if $(ENGINE),--engine $(ENGINE)) $(if $(BATCH),--batch $(BATCH))

# The arena-family experiment (issue 26, docs/tasks.md "Arena families"): PPO baseline and VI-fixed (lambda 0.95)
# trained on 1, 10 and 100 train arenas of car_arenas, evaluated on 100 held-out test arenas; cells in
# $(RESULTS)/arenas/, the figure, CSV and JSON in $(RESULTS)/figures/arenas.*; QUICK=1 a pipeline check. The batched
# engine unless ENGINE=sb3, the paper protocol unless PROTOCOL=fair. FROM=archive: from the archived cells and their
# stored evaluations, nothing trained (docs/archive.md).
arenas: setup
	$(VENV)/bin/mbb-suite arenas-experiment --results $(RESULTS) $(if $(QUICK),--quick) \
		$(if $(TIMESTEPS),--timesteps $(TIMESTEPS)) $(if $(SEEDS),--seeds $(SEEDS)) $(if $(WORKERS),--workers $(WORKERS)) \
		$(if $(PROTOCOL),--protocol $(PROTOCOL)) $(if $(ENGINE),--engine $(ENGINE)) $(if $(BATCH),--batch $(BATCH)) \
		$(if $(filter archive,$(FROM)),--from-archive)

# make figures FROM=archive RESULTS=DIR: every rebuildable figure from the archive (baselines/archive), no training:
# the registered paper and arena figures, each at its recorded budget, and the batched study table.
figures: setup
	$(if $(filter archive,$(FROM)),$(VENV)/bin/mbb-suite figure all --from-archive $(FIGURE_ARGS) && \
		$(VENV)/bin/mbb-suite ablations --from-archive --engine batched --results $(RESULTS),$(MAKE) fig2 table1 fig3 fig4 fig5 fig6 fig7)

# make strips: the README's frame strips (docs/img/strips/<task>.png) of archived trained policies: 6 frames
# of one deterministic episode (--seed: its episode seed; each one reaches the goal), no training.
STRIP = $(VENV)/bin/mbb-suite video --strip 6 --width 200 --height 200
strips: setup
	$(STRIP) --archive car__ppo-vi-fixed-lam0.95-paper-batched__seed0__47c360f0085f9d38 --seed 0 --out docs/img/strips/car.png
	$(STRIP) --archive quadrotor__ppo-mpc-fixed-lam0.95-paper-batched__seed0__4814404d12d2dfe6 --seed 2 --out docs/img/strips/quadrotor.png
	$(STRIP) --archive trap_goal__ppo-vi-fixed-lam0.95-paper-batched__seed4__19ad4a205c99654f --seed 0 --out docs/img/strips/trap_goal.png

bench: setup
	$(PY) -m mbb_suite.bench

clean:
	rm -rf runs build *.egg-info .pytest_cache
