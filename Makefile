# Two commands a fresh machine with Python 3.11 needs: `make fly` and `make test`.
#   make fly    installs the runtime only (numpy, numba, pymavlink, click) and flies the
#               embedded vehicle
#   make test   adds the test extras (and the analysis extra: matplotlib, scipy) and runs
#               the everyday suite; `make test-slow` the long runs and the real-SITL flights
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
RUNTIME := $(VENV)/.installed-runtime
TESTDEPS := $(VENV)/.installed-test
# pip's own notes (deprecation, ignored index locations) are not the program's output:
# errors still show, and a failed install still fails.
PIP := $(BIN)/python -m pip --disable-pip-version-check -qq
# MAVProxy, a real GCS peer in the integration tests, without its 3-D map's vtk/opencv
# (see pyproject.toml's test extra).
MAVPROXY := MAVProxy>=1.8.70

.PHONY: fly test test-slow test-all install install-test clean

# The suite starts hundreds of Python processes (CLI runs, vehicles, MAVProxy), each
# importing pymavlink's generated dialects (megabytes of source): without their bytecode
# cache every start compiles them again. An environment that turns the cache off
# (PYTHONDONTWRITEBYTECODE, common in containers) doubles the CPU of every start.
unexport PYTHONDONTWRITEBYTECODE

$(BIN)/python:
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH (or: make PY=python3 ...)"; exit 1; }
	$(PY) -m venv $(VENV)

$(RUNTIME): pyproject.toml | $(BIN)/python
	@echo "installing sitl-ctl's runtime into $(VENV) (once; numpy, numba, pymavlink, pyserial, click, pygeomag)"
	@$(PIP) install --no-compile -e .
	@touch $@

$(TESTDEPS): pyproject.toml $(RUNTIME)
	@echo "installing the test extras into $(VENV) (once; pytest, pytest-xdist, hypothesis, ahrs, MAVSDK, MAVProxy, matplotlib, scipy, dask)"
	@$(PIP) install --no-compile -e '.[test]'
	@$(PIP) install --no-compile --no-deps '$(MAVPROXY)'
	@touch $@

install: $(RUNTIME)
install-test: $(TESTDEPS)

# The main job: an embedded flight, no external SITL needed.
fly: $(RUNTIME)
	@$(BIN)/sitl-ctl fly

# The everyday suite: everything but the long simulations and the real-SITL flights.
# Two workers (pytest-xdist), a test file each at a time: most tests wait on a vehicle, a
# subprocess or a socket, so the suite takes about half the time on two cores.
TEST_WORKERS ?= 2
test: $(TESTDEPS)
	$(BIN)/python -m pytest -q -m "not slow and not sitl" -n $(TEST_WORKERS) --dist loadfile

# What `make test` leaves out (CI runs both): long runs, and the real ArduCopter/PX4 SITL
# flights when SITL_CTL_ARDUCOPTER / SITL_CTL_PX4 name a build (they skip with the reason otherwise).
test-slow: $(TESTDEPS)
	$(BIN)/python -m pytest -q -m "slow or sitl"

test-all: $(TESTDEPS)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build *.egg-info
