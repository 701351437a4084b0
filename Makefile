# mjx_biped — every target creates the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
EVOSAX_STAMP := $(VENV)/.installed-evosax

.PHONY: run online test bench viewer clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## run: offline SA training, 64 chains, paper settings (about 30 s on 2 cores)
run: $(STAMP)
	$(PY) -m mjx_biped.anneal --chains 64

## online: online training in MJX physics, frontal leg raise, clean / 1 deg tilt / +4.189 kg
online: $(STAMP)
	$(PY) -m mjx_biped.online --motion frontal

## test: the test suite
test: $(STAMP)
	$(PY) -m pytest -q

$(EVOSAX_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,evosax]'
	touch $(EVOSAX_STAMP)

## bench: side-by-side benchmarks (with the optional evosax baselines); writes the tables into BENCHMARKS.md
bench: $(EVOSAX_STAMP)
	$(PY) benchmarks/offline.py --write BENCHMARKS.md
	$(PY) benchmarks/baselines.py --write BENCHMARKS.md

## viewer: open the model in MuJoCo's viewer (needs a display)
viewer: $(STAMP)
	$(PY) -m mujoco.viewer --mjcf assets/biped.xml

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
