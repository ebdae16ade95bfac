# Set-up and the two entry points the README names. Idempotent: re-running skips what is there.
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip

.PHONY: setup setup-python setup-browser demo test reproduce bench

setup: setup-python setup-browser

setup-python:
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -e '.[test]'

# Debian's chromium for the browser tests (never `playwright install`: no downloads here).
setup-browser:
	@if [ ! -x /usr/bin/chromium ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	fi

demo: setup-python
	powersteer serve

test: setup
	$(PYTHON) -m pytest -q

reproduce: setup-python
	powersteer reproduce --out out/reproduce

bench: setup-python
	$(PYTHON) benchmarks/run_all.py
