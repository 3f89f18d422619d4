# granjax: the two commands of the README.
#   make demo   set up .venv and fit the bundled example data sets in fits/
#   make test   set up .venv and run the test suite
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test test-fast bench bench-quick clean venv

venv: $(STAMP)

# compileall: granjax's bytecode written once; where PYTHONDONTWRITEBYTECODE is set, every
# process would compile granjax's modules from source again (0.1 s of each granjax command here)
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m compileall -q granjax
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m granjax.demo
	$(PY) -m granjax.plot --readme-figures docs/figures

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --durations=25 tests

bench: $(STAMP)
	$(PY) -m benchmarks.run

bench-quick: $(STAMP)
	$(PY) -m benchmarks.run --quick --out benchmarks/out/quick
	test -s benchmarks/out/quick/RESULTS.md

clean:
	rm -rf $(VENV) build *.egg-info fits/*/out
