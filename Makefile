# Two commands on a fresh clone: `make demo` and `make test`. Both bootstrap .venv.
PYTHON ?= python3
VENV ?= .venv
# CPU build of torch that lies on these machines' disk; override e.g. TORCH_SPEC="torch>=2.3".
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
# ROS 2 Jazzy from the pip wheels (extra "ros") unless a sourced system ROS provides rclpy.
comma := ,
EXTRAS := $(if $(ROS_DISTRO),dev,dev$(comma)ros)
STAMP := $(VENV)/.installed

.PHONY: demo test test-all lint bench paper venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $(STAMP)

# The main job on the shipped defaults: plan the lab maze and the paper's dense map at 500 robots.
demo: $(STAMP)
	$(BIN)/swarmdiff sim params/scenarios/maze_10.yaml --out out/demo/sim_maze_10 || [ $$? -eq 3 ]
	$(BIN)/swarmdiff plan params/scenarios/maze_10.yaml --no-sim --out out/demo/maze_10
	$(BIN)/swarmdiff plan params/scenarios/env1_dense_n500.yaml --no-sim --out out/demo/env1_dense_n500
	@echo "ROS 2 run: out/demo/sim_maze_10/{summary.json,sim.png,sim.mcap}; plots: out/demo/*/plan.png, metrics: out/demo/*/metrics.json"

# The quick benchmark (every method on one N = 20 scenario per environment, closed loop)
# fails on any collision, missed goal or non-finite metric; a fresh folder, not resumed.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q
	rm -rf out/bench_quick
	$(BIN)/swarmdiff bench --quick --no-progress --out out/bench_quick

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python bench/foundation.py

# The paper's evaluation, every method side by side (README "Results"): Table I at three
# seeds up to N = 100 and one at N = 500, Table II at one (N = 500), Table III at three.
# About 2 h on 2 cores; resumable (run it again to finish), each table's CSV, markdown
# and figures in $(PAPER_OUT)/table<k>. Table I's env1 dense N = 500 row is Table II's run.
PAPER_OUT ?= out/paper
SMALL_N := env1_dense_n20 env2_n20 env1_dense_n50 env2_n50 env1_dense_n100 env2_n100
paper: $(STAMP)
	$(BIN)/swarmdiff bench --table 1 --seeds 3 --workers 2 --no-progress --scenarios $(SMALL_N) --out $(PAPER_OUT)/table1
	$(BIN)/swarmdiff bench --table 3 --seeds 3 --no-progress --out $(PAPER_OUT)/table3
	$(BIN)/swarmdiff bench --table 2 --seeds 1 --workers 2 --no-progress --out $(PAPER_OUT)/table2
	mkdir -p $(PAPER_OUT)/table1 && cp -rn $(PAPER_OUT)/table2/env1_dense_n500 $(PAPER_OUT)/table1/
	$(BIN)/swarmdiff bench --table 1 --seeds 1 --workers 2 --no-progress --scenarios env1_dense_n500 env2_n500 --out $(PAPER_OUT)/table1
	$(BIN)/swarmdiff bench --table 1 --seeds 3 --report-only --out $(PAPER_OUT)/table1

clean:
	rm -rf $(VENV) out .pytest_cache
