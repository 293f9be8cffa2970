# Two entry points: `make demo` (the main job) and `make test`. Both install what they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench install system-deps

system-deps:
	@# open3d needs libusb-1.0 at import time
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
		(apt-get install -y -q libusb-1.0-0 || (apt-get update -q && apt-get install -y -q libusb-1.0-0)) >/dev/null; fi

$(STAMP): pyproject.toml | system-deps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	@# A CPU torch where there is no GPU; a plain `torch` would pull a multi-GB CUDA build.
	if command -v nvidia-smi >/dev/null 2>&1; then $(BIN)/pip install -q torch; \
	else $(BIN)/pip install -q torch==2.13.0 || $(BIN)/pip install -q torch --index-url https://download.pytorch.org/whl/cpu; fi
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(STAMP)

install: system-deps $(STAMP)

demo: install
	$(BIN)/sogm demo --out runs/demo

test: install
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

# nav_compare.py, nav_contacts.py, flow_target.py and nav_velocity.py read results, logs and runs made by the others:
# they need their inputs
bench: install
	for b in benchmarks/*.py; do case $$b in *nav_compare.py|*nav_contacts.py|*flow_target.py|*nav_velocity.py) continue;; esac; \
		$(BIN)/python $$b || exit 1; done
