# Two commands from a fresh machine with Python 3.11+: `make demo`, then `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-slow bench maps clean browser

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,ray]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/duckiesim run --out out/demo --overwrite --save-scans --rrd out/demo/run.rrd

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/duckiesim bench --json out/bench.json

clean:
	rm -rf out

# The browser tests/test_webview.py drives (headless, software-rendered): Debian's chromium.
browser:
	command -v chromium >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

# Rebuild the shipped maps from the shipped worlds (slam poses, deterministic).
maps: $(STAMP)
	for world in default corridor office; do $(BIN)/duckiesim map --world $$world --out maps/$$world --no-progress; done
