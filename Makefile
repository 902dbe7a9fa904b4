# carslam — two set-up commands for a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast bench lint format typecheck gen-c check-c sim bench-slam hil hil-daemon hil-explore bookworm armhf clean kernels kernels-if-needed

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# The SLAM and explorer kernels compiled ahead of time (python -m carslam.aot; docs/slam.md
# "Kernel backends"): carslam/mapping/_kernels_aot.*.so and
# carslam/explore/_explore_kernels_aot.*.so, so that mapping and exploring need no numba/LLVM
# at run time (docs/slam.md, Memory).  `kernels-if-needed` rebuilds only when the module is missing or stale
# (kernels.py or numba/numpy changed); a failed build (no C compiler...) only warns: the
# kernels are then JIT-compiled as before.
AOT_WARNING := echo "make: WARNING: the AOT kernels were not built; numba JIT-compiles them instead"

kernels: $(STAMP)
	$(PY) -m carslam.aot build || $(AOT_WARNING)

kernels-if-needed: $(STAMP)
	@$(PY) -m carslam.aot build --if-needed || $(AOT_WARNING)

demo: kernels-if-needed
	$(VENV)/bin/carslam demo

# `make test` runs in two parts.  The long tests that run in simulated time and assert nothing
# about wall-clock time (calibration, exploration in the simulator, the consistency check on the
# Intel log) are spread over every core (pytest-xdist); everything else -- the daemon, the
# transport, the HIL guest, whose deadlines and cadences are measured -- runs after them, alone.
PARALLEL_TESTS := tests/calibrate tests/explore/test_explore_sim.py tests/mapping/test_consistency.py

test: kernels-if-needed
	rc=0; \
	$(PY) -m pytest -m "not bench" -n auto $(PARALLEL_TESTS) || rc=$$?; \
	$(PY) -m pytest -m "not bench" $(addprefix --ignore=,$(PARALLEL_TESTS)) || rc=$$?; \
	exit $$rc

test-fast: kernels-if-needed
	$(PY) -m pytest -m "not slow and not hil and not bench"

bench: kernels-if-needed
	$(PY) -m bench

# SLAM accuracy/CPU/memory table on the real logs and the simulator's worlds (takes minutes).
bench-slam: kernels-if-needed
	$(PY) -m bench slam

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

# Regenerate the firmware's C sources from dbc/carslam.dbc (a test fails when they are stale).
gen-c: $(STAMP)
	$(PY) tools/gen_c.py

check-c: $(STAMP)
	$(PY) tools/gen_c.py --check

# A quick offline simulator run of the office world, with its plot.
sim: kernels-if-needed
	$(VENV)/bin/carslam sim --world office --offline --record out/sim-office --plot out/sim-office.png

# Hardware-in-the-loop tests on a real SocketCAN vcan0 inside a User-Mode Linux guest.
hil: $(STAMP)
	$(PY) -m pytest tests/hil -q

# The daemon end to end on vcan0 alone (daemon, fake STM32, clients and candump as processes in
# the guest; docs/hil.md); `make test` runs it with the rest of tests/hil.
hil-daemon: $(STAMP)
	$(PY) -m pytest tests/hil -q -s -k daemon_end_to_end

# The explorer end to end on vcan0 (the daemon exploring, the fake STM32 with the simulator's
# car in the office world, an e-stop client and candump as processes in the guest;
# docs/hil.md): on request, not in `make test` (it needs a guest with its CPU).
hil-explore: $(STAMP)
	CARSLAM_HIL_EXPLORE=1 $(PY) -m pytest tests/hil -q -s -k explore_end_to_end

# The car's library versions (Debian bookworm: numba 0.56, numpy 1.24) on this machine.
bookworm: $(STAMP)
	$(PY) tools/bookworm/check.py

# The car's armhf stack under qemu-arm (slow: minutes; not part of `make test`).
armhf: $(STAMP)
	bash tools/install-system-deps.sh --armhf
	$(PY) tools/armhf/armhf.py build
	$(PY) tools/armhf/armhf.py test

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
	rm -f carslam/mapping/_kernels_aot*.so carslam/mapping/_kernels_aot*.pyd
	rm -f carslam/explore/_explore_kernels_aot*.so carslam/explore/_explore_kernels_aot*.pyd
