# One-command set-up and jobs. `make demo` and `make test` create .venv on first use.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# ROS traffic stays on this machine; a per-run domain id keeps parallel runs apart.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import os; print(20 + os.getpid() % 60)')
export ROS_LOG_DIR ?= $(CURDIR)/log/ros
export MPLBACKEND := Agg

.PHONY: demo test bench install clean demo-data

install: $(STAMP)

$(STAMP): requirements.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --disable-pip-version-check -r requirements.txt
	$(VENV)/bin/pip install -q --disable-pip-version-check --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m ukf_orientation_node.demo --data-dir data --dataset 0 --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/pip install -q --disable-pip-version-check -r requirements-bench.txt
	$(PY) benchmarks/run_all.py --data-dir ../shared/data/hw2_p2

demo-data: $(STAMP)
	$(PY) -m imu_replay_node.simulator --out data --dataset 0 --seed 0 --duration 40 --frozen-gyro-episodes 0

clean:
	rm -rf $(VENV) build install log out *.egg-info
