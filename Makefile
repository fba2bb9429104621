# Two entry points (see README): `make study` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/flowctl: pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e ".[dev,dask,rl,docs,openfoam]"
	touch $(BIN)/flowctl

venv: $(BIN)/flowctl

test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

study: venv
	$(BIN)/flowctl study blasius --out runs/blasius

study-quick: venv
	$(BIN)/flowctl study blasius --config quick --out runs/blasius-quick

study-cylinder: venv
	$(BIN)/flowctl study cylinder --out runs/cylinder

study-cylinder-quick: venv
	$(BIN)/flowctl study cylinder --config quick --out runs/cylinder-quick

# the DRL study beside the adaptive loop and the CFD-side search of a cylinder study on the
# same grid and sustained window (the cylinder 'tiny' preset); both resume
.PHONY: study-drl
study-drl: venv
	$(BIN)/flowctl study cylinder --config tiny --out runs/cylinder-tiny --resume
	$(BIN)/flowctl study drl --out runs/drl --resume --set compare.cylinder_run=runs/cylinder-tiny

bench: venv
	for f in benchmarks/bench_*.py; do $(BIN)/python $$f || exit 1; done

# API documentation from the numpydoc docstrings; warnings are errors (as in CI)
docs: venv
	$(BIN)/sphinx-build -W --keep-going -q -b html docs docs/_build/html

.PHONY: venv test study study-quick study-cylinder study-cylinder-quick bench docs
