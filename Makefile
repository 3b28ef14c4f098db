# Two commands do everything on a fresh machine with Python 3.11 and pip:
#   make demo   - create .venv, install pinned deps, replay a sample bag through the nodes, report
#   make test   - create .venv if needed, lint, type-check the core, run the whole test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint bench clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check mvg_ros test launch
	$(BIN)/mypy mvg_ros/core

test: lint
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m 'not whole_machine'
	$(BIN)/python -m pytest -q -m whole_machine

demo: $(STAMP)
	$(BIN)/python -m mvg_ros.demo

bench: $(STAMP)
	$(BIN)/mvg-ros bench convert
	$(BIN)/mvg-ros bench synth
	$(BIN)/mvg-ros bench stereo

clean:
	rm -rf $(VENV) out build *.egg-info
