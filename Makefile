# Every target creates the venv and installs the project first, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Root machines (CI) also get the NFQUEUE injector; it needs Debian libnetfilter-queue-dev (deploy/apt-packages.txt).
EXTRAS := dev$(shell [ "$$(id -u)" = 0 ] && [ -e /usr/include/libnetfilter_queue/libnetfilter_queue.h ] && echo ,netem)
# the stamp names the extras, so a venv made before the headers were installed is upgraded with [netem]
STAMP := $(VENV)/.installed.$(EXTRAS)

.PHONY: venv test demo bench lint clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || { echo "make: cannot create $(VENV) with $(PY) -m venv (Debian: apt-get install python3-venv)" >&2; exit 1; }
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	rm -f $(VENV)/.installed*
	touch $(STAMP)

test: venv
	@[ -n "$$CI" ] || deploy/apt-packages.sh hint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# As root: install the missing system packages first (the NFQUEUE injector's headers etc.), then the venv
# with [netem], then the demo in two network namespaces. Not root, or nothing installable: the demo says in
# one line why it runs in local mode (loopback, delay emulated in-process).
demo:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && [ -n "$$(deploy/apt-packages.sh missing)" ]; then \
	  deploy/apt-packages.sh install >/dev/null 2>&1 || echo "make demo: could not install $$(deploy/apt-packages.sh missing | tr '\n' ' ')(apt-get failed); continuing" >&2; \
	fi
	@$(MAKE) --no-print-directory venv
	$(BIN)/teleop demo

bench: venv
	$(BIN)/python -m bench $(BENCH)

lint: venv
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
