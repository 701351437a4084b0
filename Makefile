# mjx_biped — every target creates the virtual environment it needs.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test bench viewer clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

## run: offline SA training, 64 chains, paper settings (about 30 s on 2 cores)
run: $(STAMP)
	$(PY) -m mjx_biped.anneal --chains 64

## test: the test suite
test: $(STAMP)
	$(PY) -m pytest -q

## bench: side-by-side benchmarks (offline SA, online loop vs native MuJoCo); writes their tables into BENCHMARKS.md
bench: $(STAMP)
	$(PY) benchmarks/offline.py --write BENCHMARKS.md
	$(PY) benchmarks/online.py --write BENCHMARKS.md

## viewer: open the model in MuJoCo's viewer (needs a display)
viewer: $(STAMP)
	$(PY) -m mujoco.viewer --mjcf assets/biped.xml

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
