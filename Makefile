# Fresh-machine set-up and the two commands README.md gives: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv run test lint bench clean

venv: $(STAMP)

# The official ROS 2 command-line tools (ros2 run/launch/topic/param/...) as wheels, where that
# folder exists beside the clone; the suite's ros2 CLI tests use them (without: a pytest summary
# line says they did not run). A ROS 2 install brings the same tools.
ROS2_TOOLS := ../shared/ros2-tools

# The package's bytecode, written ahead: where PYTHONDONTWRITEBYTECODE is set (as in CI) every
# process (each node, each CLI call) would compile the modules it imports again.
BYTECODE = $(BIN)/python -m compileall -q marl_ros sim_nodes

# The pins go in with uv (pinned in requirements.txt too; it fetches and unpacks in parallel
# and writes the bytecode on every core: on a fresh 2-core machine 19 s where pip took 66 s),
# from the same registry; pip installs them instead wherever uv cannot.
PIP = $(BIN)/python -m pip install --quiet --disable-pip-version-check
PINS = { $(PIP) "$$(grep -E '^uv==' requirements.txt)" && \
	$(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode -r requirements.txt; } \
	|| { echo "uv could not install the pins: pip installs them"; \
	grep -vE '^uv==' requirements.txt > $(VENV)/pins-without-uv.txt && \
	$(PIP) -r $(VENV)/pins-without-uv.txt; }

# Re-runs only when the pins, the package metadata or the tools' wheels change; safe to run again.
$(STAMP): requirements.txt setup.py setup.cfg package.xml $(wildcard $(ROS2_TOOLS)/wheels/*.whl)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PINS)
	$(PIP) --no-deps --no-build-isolation -e .
	$(BYTECODE)
	@if [ -x $(ROS2_TOOLS)/install.sh ]; then $(ROS2_TOOLS)/install.sh $(VENV); \
	else echo "no $(ROS2_TOOLS): the ros2 command-line tests will not run"; fi
	@touch $(STAMP)

# The main job: GridWorld sim, learner and recorder as separate ROS 2 nodes, learning in
# lockstep; each run writes a new folder (checkpoint, episodes, summary, logs, run.mcap). The
# learner node's kernels first (about a minute the first time, cached after: about 2 s).
RUN_DIR = runs/make-run-$(shell date +%Y%m%d-%H%M%S)
run: venv
	$(BIN)/marl-ros compile
	$(BIN)/marl-ros launch --domain gridworld --steps 20000 --out $(RUN_DIR) --record $(RUN_DIR)/run.mcap

# Every kernel compiled first (the per-step and the whole-run ones side by side in two processes;
# one compile serves every domain; cached: a few seconds after the first time), so that no worker
# compiles them beside the timing-sensitive ROS tests of the others. Three workers on 2 cores (a
# test file stays on one): most tests wait on processes starting and on DDS discovery and
# acknowledgements, and a third worker fills those waits (stage 1 took 330 s instead of 494 s,
# the tests' own durations unchanged), the longest files first (test/conftest.py: xdist would
# order files by their number of tests, which left the few long ROS tests to the end). Then the
# tests marked `alone` in one process: the DDS flood tests and the lockstep recording time out
# or drop messages when another worker shares the cores. Both parts run; the exit status fails
# if either failed.
WORKERS ?= 3
test: venv
	$(BYTECODE)
	$(BIN)/marl-ros compile --runs
	@status=0; \
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile --no-loadscope-reorder -m "not alone" \
		|| status=$$?; \
	$(BIN)/python -m pytest -q -m alone || status=$$?; \
	exit $$status

lint: venv
	$(BIN)/ruff check .

bench: venv
	$(BIN)/python bench/simulators.py

clean:
	rm -rf $(VENV) build install log *.egg-info
