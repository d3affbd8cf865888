# One venv, every version pinned in requirements.txt (torch==2.13.0: the CPU build on this machine).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell sha1sum requirements.txt | cut -c1-12)
SEED   ?= 9
EPISODES ?= 200
OUT    ?= artifacts
MODELS ?=
# Every core: pytest-xdist workers and evaluation processes (the files' bytes do not depend on how many).
NPROC  ?= $(shell nproc 2>/dev/null || echo 2)

.PHONY: install test bench paper-tables clean

install: $(STAMP)

# pip byte-compiles what it installs on one core; compileall does it on every core (half the time on
# two), but for the one file torch ships in Python 3.12 syntax (pip skips it too).
$(STAMP): requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --no-compile -r requirements.txt
	$(PY) -m compileall -q -j 0 -x py312_intrinsics $(VENV)/lib
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -W ignore::DeprecationWarning -n $(NPROC) --dist loadgroup --durations=15 tests

bench: $(STAMP)
	$(PY) vfm.py bench --json

# Tables 4.1-4.4 and Figure 4.1: RAND and FRONTIER always, learned methods from $(OUT)/models/METHOD-tK.pt
# (or MODELS); a missing model is named and left out.
# `make paper-tables OUT=runs/fresh MODELS=artifacts/models` re-evaluates the shipped models from scratch.
paper-tables: $(STAMP)
	$(PY) vfm.py paper-tables --out $(OUT) $(if $(MODELS),--models $(MODELS)) --seed $(SEED) --episodes $(EPISODES) --workers $(NPROC)

clean:
	rm -rf $(VENV) runs .pytest_cache
