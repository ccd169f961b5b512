# Two jobs for a fresh machine:
#   make demo   - the device controller against the HIL simulator over virtual CAN (shipped policies)
#   make test   - the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test venv lint bench clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the local CPU wheel (an unpinned torch pulls a multi-GB CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[sim,train,dev,remote,calib,validate]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/afo-hil demo --duration 10 --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf out runs .pytest_cache
