# Two entry points for a fresh machine with Python >= 3.11:
#   make demo   - install into .venv (with the report extra) and run a short experiment on the default team:
#                 it watches, learns, plays, compares against every baseline and ends with the table
#   make test   - install into .venv (with test extras) and run the test suite
#   make demo-quick - the same protocol in about a minute: in one process, on truth poses, K=2, E=2
#   make demo-full - the headline protocol (headline seeds 1-5 x 10 evaluation starts, K = 6), its parts run
#                    in as many processes as the machine has cores (about an hour on 2)
#   make team   - launch the default team and let it play (Ctrl-C stops every process)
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

REPORT := $(VENV)/.installed-report

# Installs are quiet: pip's output goes to a log, printed whole (with its path) only when an install fails.
#   $(call quiet_install,PYTHON,PIP ARGS,LOG)
define quiet_install
	@echo 'installing $(2) (pip log: $(3))'
	@mkdir -p "$$(dirname "$(3)")"
	@$(1) -m pip install $(2) >>"$(3)" 2>&1 || { cat "$(3)"; echo 'install failed: pip install $(2); log in $(3)' >&2; exit 1; }
endef

# `protege experiment` options for the demo targets, e.g. make demo EXPERIMENT_ARGS=--in-process
EXPERIMENT_ARGS ?=

.PHONY: demo demo-quick demo-full team test test-wheel bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -m venv $(VENV) || { echo "cannot create $(VENV) with $(PYTHON) -m venv (Debian: apt-get install python3-venv)" >&2; exit 1; }
	$(call quiet_install,$(BIN)/python,--upgrade pip,$(VENV)/install.log)
	$(call quiet_install,$(BIN)/python,-e ".[test]",$(VENV)/install.log)
	@touch $(STAMP)

# the experiment's pictures need matplotlib: the report extra (the test extras include it too)
$(REPORT): $(STAMP)
	$(call quiet_install,$(BIN)/python,-e ".[report]",$(VENV)/install.log)
	@touch $(REPORT)

demo: $(REPORT)
	$(BIN)/protege experiment deploy/teams/soccer.toml --quick $(EXPERIMENT_ARGS)

demo-quick: $(REPORT)
	$(BIN)/protege experiment deploy/teams/soccer.toml --quick --in-process --truth $(EXPERIMENT_ARGS)

# the headline mode until the launched team runs at 4x real time or better: in-process under vision
demo-full: $(REPORT)
	$(BIN)/protege experiment deploy/teams/soccer.toml --in-process --role headline --demos 6 --evals 10 \
	    --jobs $$(nproc 2>/dev/null || echo 1) $(EXPERIMENT_ARGS)

team: $(STAMP)
	$(BIN)/protege launch deploy/teams/soccer.toml

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The wheel is built from this tree (stale build/ output removed first: it would ship deleted modules),
# installed with its test extras into a throw-away venv, and the copied tests/ run from a temp directory
# (pytest reads only its settings from this tree's pyproject.toml), after checking that `protege` resolves
# to the installed copy and not to this tree.
test-wheel: $(STAMP)
	rm -rf build dist
	@$(BIN)/python -m pip wheel --no-deps . -w dist/ >dist.log 2>&1 || { cat dist.log; echo "building the wheel failed" >&2; exit 1; }
	@rm -f dist.log
	rm -rf build
	@set -e; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	wheel=$$(ls "$(CURDIR)"/dist/protege-*.whl); \
	$(PYTHON) -m venv "$$tmp/venv"; \
	pip_quiet() { "$$tmp/venv/bin/python" -m pip install "$$@" >>"$$tmp/pip.log" 2>&1 \
	    || { cat "$$tmp/pip.log"; echo "install failed: pip install $$*" >&2; exit 1; }; }; \
	echo "installing $$wheel[test] into a fresh venv"; \
	pip_quiet --upgrade pip; \
	pip_quiet "$$wheel[test]"; \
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
