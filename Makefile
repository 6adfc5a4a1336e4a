# The two commands a new user needs (see README):
#   make sample     set everything up, then run the main job on the shipped sample
#   make test       set everything up, then run lint and the whole test suite (what CI runs)
#   make test-fast  the same without the tests marked slow (the long end-to-end flights and runs)
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: sample test test-fast setup lint clean browser

setup: $(STAMP)

# System libraries first (open3d needs libusb-1.0), then the virtual environment and the package.
$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' || \
	  { echo "error: Python >= 3.11 is required ($(PYTHON) is $$($(PYTHON) --version 2>&1)); set PYTHON=python3.11"; exit 1; }
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing the system library libusb-1.0 (needed by open3d) with apt-get"; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)) || \
	     { echo "error: could not install libusb-1.0-0; install it and rerun"; exit 1; }; \
	  else \
	    echo "error: the system library libusb-1.0 (needed by open3d) is missing."; \
	    echo "       fix: sudo apt-get install libusb-1.0-0   (Fedora: sudo dnf install libusb1; macOS: brew install libusb)"; \
	    exit 1; \
	  fi; \
	fi
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

sample: $(STAMP)
	$(BIN)/recon run sample_data/tower-sample.mcap -o runs/sample

# ruff everywhere; the type checker (basedpyright: pyright with its runtime as a wheel) on what is clean
# so far ([tool.basedpyright] include in pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/basedpyright --pythonpath $(BIN)/python

# The browser tests drive Debian's chromium with Playwright (playwright cannot download a browser offline).
CHROMIUM ?= /usr/bin/chromium
browser:
	@if [ ! -x "$(CHROMIUM)" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing chromium for the browser tests with apt-get"; \
	    (apt-get install -y -qq chromium >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null && apt-get install -y -qq chromium >/dev/null)) || \
	     echo "warning: could not install chromium; the browser tests will be skipped"; \
	  else \
	    echo "warning: $(CHROMIUM) is missing: the browser tests will be skipped."; \
	    echo "         fix: sudo apt-get install chromium   (or set CHROMIUM=/path/to/chromium)"; \
	  fi; \
	fi

test: lint browser
	AERIAL_CHROMIUM=$(CHROMIUM) $(BIN)/pytest

test-fast: lint browser
	AERIAL_CHROMIUM=$(CHROMIUM) $(BIN)/pytest -m "not slow"

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
