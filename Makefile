# Every target creates the venv and installs the project first, so a fresh clone needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Root machines (CI) also get the NFQUEUE injector; it needs Debian libnetfilter-queue-dev (deploy/apt-packages.txt).
EXTRAS := dev$(shell [ "$$(id -u)" = 0 ] && [ -e /usr/include/libnetfilter_queue/libnetfilter_queue.h ] && echo ,netem)

.PHONY: venv test demo bench lint clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[$(EXTRAS)]"
	touch $(STAMP)

test: venv
	@[ -n "$$CI" ] || deploy/apt-packages.sh hint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: venv
	$(BIN)/teleop demo

bench: venv
	$(BIN)/python -m bench $(BENCH)

lint: venv
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) runs .pytest_cache
