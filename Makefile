# torch_imgeom: `make demo`, `make test`, `make bench`. Each sets up .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
TORCH_SPEC := torch==2.13.0

.PHONY: venv demo test bench lint clean

$(VENV)/.installed: setup.py pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet $(TORCH_SPEC)
	$(PIP) install --quiet --no-build-isolation -e '.[test]'
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m torch_imgeom.verify

test: venv
	$(VENV)/bin/ruff check .
	$(PY) -m pytest

bench: venv
	$(PY) benchmarks/run.py

lint: venv
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
