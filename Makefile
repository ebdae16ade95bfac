# Set-up and the two entry points the README names. Idempotent: re-running skips what is there.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip

.PHONY: setup setup-python setup-browser demo lint test test-fast reproduce bench

setup: setup-python setup-browser

setup-python:
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -e '.[test]'

# Debian's chromium for the browser tests (never `playwright install`: no downloads here).
setup-browser:
	@if [ ! -x /usr/bin/chromium ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	fi

# The demo starts in the bicycle law (the rolling bike without a torque sensor); at standstill it runs
# its standstill law, the robust DOB (PATCH /api/sim {"speed_m_s": 3, "rider_profile": "slalom"} to ride).
demo: setup-python
	POWERSTEER_ASSIST_MODE=bicycle powersteer serve

# ruff (pyproject.toml [tool.ruff]) and mypy ([tool.mypy]): the tests run only on code both accept
lint: setup-python
	$(PYTHON) -m ruff check .
	$(PYTHON) -m mypy

test: setup lint
	$(PYTHON) -c "import hwio.batch"  # compile the tick kernels once (13–26 s), before anything is timed
	$(PYTHON) -m pytest -q --durations=25

# the quick loop while editing: no browser, none of the tests marked slow (tests/conftest.py)
test-fast: setup-python
	$(PYTHON) -c "import hwio.batch"
	$(PYTHON) -m pytest -q -m "not slow and not browser"

reproduce: setup-python
	powersteer reproduce --out out/reproduce

bench: setup-python
	$(PYTHON) benchmarks/run_all.py

# Mutation testing of the safety path with cosmic-ray (docs/mutation.md): ≈ 15–40 min on 2 cores,
# not part of CI. Results in out/mutation/summary.md and survivors.md; fails on an unexplained survivor.
.PHONY: mutation
mutation: setup-python
	$(PIP) install --quiet -e '.[test,mutation]'
	$(PYTHON) tests/mutation/run.py --out out/mutation
