# Fresh-machine set-up and the two commands README.md gives: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv run test lint bench clean

venv: $(STAMP)

# Re-runs only when the pins or the package metadata change; safe to run again.
$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.txt
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# The main job: GridWorld sim, learner and recorder as separate ROS 2 nodes, learning in
# lockstep; each run writes a new folder (checkpoint, episodes, summary, logs, run.mcap).
RUN_DIR = runs/make-run-$(shell date +%Y%m%d-%H%M%S)
run: venv
	$(BIN)/marl-ros launch --domain gridworld --steps 20000 --out $(RUN_DIR) --record $(RUN_DIR)/run.mcap

test: venv
	$(BIN)/python -m pytest -q

lint: venv
	$(BIN)/ruff check .

bench: venv
	$(BIN)/python bench/simulators.py

clean:
	rm -rf $(VENV) build install log *.egg-info
