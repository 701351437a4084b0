# mjx_biped — every target creates the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EVOSAX_STAMP := $(VENV)/.installed-evosax

.PHONY: run online sweep envelope test bench viewer video clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## run: offline SA training, 64 chains, the converging default (config.CONVERGING; add --paper for the paper's settings)
run: $(STAMP)
	$(PY) -m mjx_biped.anneal --chains 64

## online: online training in physics (native MuJoCo on a CPU, MJX on an accelerator: --physics), frontal leg raise,
## clean / 1 deg tilt / +4.189 kg
online: $(STAMP)
	$(PY) -m mjx_biped.online --motion frontal

## sweep: the default temperature-schedule sweep (sweeps/schedules.toml; resumable, results/schedules/)
SWEEP ?= sweeps/schedules.toml
sweep: $(STAMP)
	$(PY) -m mjx_biped.sweep $(SWEEP)

## envelope: the online robustness envelope (sweeps/envelope.toml: tilt x added mass x both motions, native
## physics; resumable, results/envelope/); ENVELOPE=sweeps/paper_online.toml runs the paper's three conditions
ENVELOPE ?= sweeps/envelope.toml
envelope: $(STAMP)
	$(PY) -m mjx_biped.sweep $(ENVELOPE)

## test: the test suite, its files shared by TEST_WORKERS pytest-xdist workers (its compiles are mostly one core's)
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

$(EVOSAX_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,evosax]'
	touch $(EVOSAX_STAMP)

## bench: side-by-side benchmarks (offline SA, online loop vs native MuJoCo, the default job's loop vs bare native
## and bare MJX, the MJX loop's parts, online SA epochs compiled whole or op by op, baselines with the optional evosax, optimisers at equal wall time,
## 2 processes against 1); writes their tables into BENCHMARKS.md
bench: $(EVOSAX_STAMP)
	$(PY) benchmarks/offline.py --write BENCHMARKS.md
	$(PY) benchmarks/online.py --write BENCHMARKS.md
	$(PY) benchmarks/job.py --physics native,mjx --write BENCHMARKS.md
	$(PY) benchmarks/mjx_parts.py --write BENCHMARKS.md
	$(PY) benchmarks/sa_epoch.py --write BENCHMARKS.md
	$(PY) benchmarks/baselines.py --write BENCHMARKS.md
	$(PY) benchmarks/walltime.py --write BENCHMARKS.md
	$(PY) benchmarks/distributed.py --write BENCHMARKS.md

## viewer: open the model in MuJoCo's viewer (needs a display)
viewer: $(STAMP)
	$(PY) -m mujoco.viewer --mjcf assets/biped.xml

## video: render robot ROBOT (default 0) of run RUN (default: the newest runs/online-*) to RUN/robotROBOT.mp4,
## headless with OSMesa; installs Debian's libosmesa6 (if missing) and the [video] extra, for this target only
RUN ?= $(lastword $(sort $(wildcard runs/online-*)))
ROBOT ?= 0
VIDEO_STAMP := $(VENV)/.installed-video
SUDO := $(if $(filter 0,$(shell id -u)),,sudo)

$(VIDEO_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,video]'
	touch $(VIDEO_STAMP)

video: $(VIDEO_STAMP)
	@test -n "$(RUN)" || { echo "make video: no runs/online-* directory; make one with python -m mjx_biped.online, or pass RUN=DIR" >&2; exit 2; }
	@if $(PY) -c "import ctypes.util, sys; sys.exit(ctypes.util.find_library('OSMesa') is None)"; then :; \
	elif command -v apt-get >/dev/null; then \
		echo "make video: installing libosmesa6 (headless OpenGL)"; \
		$(SUDO) apt-get update -qq && $(SUDO) DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null; \
	else echo "make video: OSMesa (libOSMesa.so) is missing and there is no apt-get; install it by hand" >&2; exit 1; fi
	MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa $(PY) -m mjx_biped.video $(RUN) --robot $(ROBOT) --out $(RUN)/robot$(ROBOT).mp4

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
