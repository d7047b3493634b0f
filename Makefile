# Two commands do all the set-up: `make serve` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The package's extras `make install` adds, one a line (the tests need each of them).
EXTRAS := test
EXTRAS += ray
EXTRAS += postgres
comma := ,
empty :=
space := $(empty) $(empty)

.PHONY: serve test install lint clean chromium postgresql

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml Makefile
	$(BIN)/pip install --quiet -e '.[$(subst $(space),$(comma),$(strip $(EXTRAS)))]'
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/disco serve --host 127.0.0.1 --port 8000

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Browser tests drive Debian's Chromium through Playwright (never `playwright install`); the HTTPS
# test makes it trust a CA with NSS's certutil (libnss3-tools).
chromium:
	@scripts/install_chromium.sh

# Database tests also run on a PostgreSQL cluster they start themselves (Debian's server).
postgresql:
	@scripts/install_postgresql.sh

# Two test processes, a test file each at a time: many tests wait on wall-clock trials, servers
# and browsers, so two overlap well even on two cores. TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 2

test: $(STAMP) chromium postgresql
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

clean:
	rm -rf $(VENV) build *.egg-info
