# Two entry points on a fresh machine: `make demo` and `make test` (README).
PY ?= python3
VENV ?= .venv
BIN = $(VENV)/bin
STAMP = $(VENV)/.installed

.PHONY: demo test test-slow install clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The CPU build of torch first: an unpinned torch pulls a multi-GB CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/pipeline demo --out demo-out

test: $(STAMP)
	$(BIN)/python -m pytest

# The checks too long for CI (tens of minutes on 2 cores), run by hand; see the README.
test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow -s

clean:
	rm -rf $(VENV) demo-out
