# Two commands on a fresh Debian/Ubuntu machine: `make demo` and `make test`.
# Each creates .venv, installs the package, makes sure LLVM >= 17 is present
# (installing libllvm19 with apt-get as root), then runs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test fuzz bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade -q pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)
	$(PY) -c 'from optical_models.variant import _main; _main(["--ensure-llvm"])'

demo: setup
	$(VENV)/bin/optical-models demo --out out

test: setup
	$(PY) -m pytest -q tests

# The property-based suite of tests/test_fuzz.py with 1000 examples per property (make test runs 25, ~10 s; 1000 took 233 s on the 2-core dev machine).
fuzz: setup
	OPTICAL_MODELS_FUZZ_EXAMPLES=1000 $(PY) -m pytest -q tests/test_fuzz.py

bench: setup
	$(PY) -m benchmarks.ladder

clean:
	rm -rf $(VENV) out
