# Two entry points for a fresh machine with Python >= 3.11:
#   make demo   - install into .venv and run the default team simulation
#   make test   - install into .venv (with test extras) and run the test suite
#   make test-wheel - build the wheel, install it (no -e) in a fresh venv, run the tests against it
#                     from a directory outside the tree, so what ships is what is tested
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

# Which tests run against the wheel (pytest -m). What the install changes is what the processes
# (`python -m protege...`), entry points, console script and shipped data see: the integration tests
# and the `installed` ones (every module imports, data files, node kinds, CLI). Pure unit tests behave
# the same once every module imports, so they run only in `make test`. The whole suite (but for tests
# that read docs/ or bench/):  make test-wheel WHEEL_TESTS="not source_tree"
WHEEL_TESTS ?= (integration or installed) and not source_tree

.PHONY: demo test test-wheel bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/protege launch deploy/teams/soccer.toml

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The wheel is built from this tree (stale build/ output removed first: it would ship deleted modules),
# installed with its test extras into a throw-away venv, and the copied tests/ run from a temp directory
# (pytest reads only its settings from this tree's pyproject.toml), after checking that `protege` resolves
# to the installed copy and not to this tree.
test-wheel: $(STAMP)
	rm -rf build dist
	$(BIN)/python -m pip wheel --quiet --no-deps . -w dist/
	rm -rf build
	@set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	wheel=$$(ls "$(CURDIR)"/dist/protege-*.whl); \
	$(PYTHON) -m venv "$$tmp/venv"; \
	"$$tmp/venv/bin/python" -m pip install --quiet --upgrade pip; \
	"$$tmp/venv/bin/python" -m pip install --quiet "$$wheel[test]"; \
	cp -r "$(CURDIR)/tests" "$$tmp/tests"; \
	cd "$$tmp"; \
	"$$tmp/venv/bin/python" -c "import protege, sys; f = protege.__file__; print('testing', f); \
	sys.exit(0 if f.startswith('$$tmp/venv/') else 'protege is not the installed wheel: ' + f)"; \
	"$$tmp/venv/bin/python" -m pytest -q -p no:cacheprovider -c "$(CURDIR)/pyproject.toml" --rootdir "$$tmp" \
	    -m "$(WHEEL_TESTS)" tests

bench: $(STAMP)
	for b in bench/bench_*.py; do $(BIN)/python $$b --quick || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache build dist
