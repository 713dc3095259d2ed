# Every target creates its own virtual environment, so both README commands work on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CAMPAIGN ?= campaigns/paper-acceleration.toml
JOBS ?= 2

.PHONY: setup browser report test lint bench nightly clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# Headless Chromium for the report's browser test (Debian's package; needs root for apt-get).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null; \
	  else echo "chromium missing: install Debian's 'chromium' package for the browser test"; fi; }

# The main job: the default campaign, its results and its HTML report under reports/.
# Exit status 1 (a gate failed) and 3 (inconclusive) are verdicts, not errors: the report shows
# them. 2 (bad input) and 4 (errored runs or an internal error) stop make.
report: $(STAMP)
	rc=0; $(BIN)/python -m ncsverify run $(CAMPAIGN) --jobs $(JOBS) || rc=$$?; \
	  [ $$rc -eq 0 ] || [ $$rc -eq 1 ] || [ $$rc -eq 3 ]

test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# Long campaigns belong here (CI nightly), not in the test suite.
nightly: $(STAMP)
	$(BIN)/python -m ncsverify run campaigns/nightly.toml --jobs $(JOBS) --junit reports/nightly/junit.xml

clean:
	rm -rf $(VENV) reports/*/
