# Two commands do all set-up on a fresh Debian machine:
#   make demo   - create .venv, install everything, run the main job on the built-in default
#   make test   - create .venv, install everything, run the lint gate (ruff) and the test suite
PY ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_OUT ?= demo_out
DEB_PACKAGES := libusb-1.0-0 libgomp1 chromium

.PHONY: demo test deps system-deps clean figures bench

# Debian packages the stack needs (libusb: `import open3d` fails without it; chromium: the
# label app's browser tests, driven by Playwright). Installed only
# when run as root and only when missing; otherwise a hint is printed.
system-deps:
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing Debian packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else echo "missing Debian packages:$$missing (run: sudo apt-get install$$missing)"; exit 1; fi; \
	fi

$(BIN)/python:
	$(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

deps: system-deps $(VENV)/.installed

# The main job: the smoke dataset (synthetic scenes, shipped RCV model, dense grasps) in HDF5,
# checked, summarised and written as a rerun recording (open it with .venv/bin/rerun).
demo: deps
	$(BIN)/gg-data build-dataset --pipeline smoke --out $(DEMO_OUT)/smoke_ds --workers 2
	$(BIN)/gg-data validate $(DEMO_OUT)/smoke_ds
	$(BIN)/gg-data info $(DEMO_OUT)/smoke_ds
	$(BIN)/gg-data review $(DEMO_OUT)/smoke_ds --out $(DEMO_OUT)/smoke.rrd

test: deps
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

figures: deps
	$(BIN)/python docs/figures/frames_diagram.py
	$(BIN)/python docs/figures/contact_sheet.py
	$(BIN)/python docs/figures/grasp_generators.py
	$(BIN)/python docs/figures/dataset_layout.py
	$(BIN)/python docs/figures/label_screens.py

bench: deps
	$(BIN)/python benchmarks/bench_synth.py
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/bench_grasps.py
	$(BIN)/python benchmarks/bench_rcv.py
	$(BIN)/python benchmarks/bench_dataset.py
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/bench_xarm.py $(DEMO_OUT)/smoke_ds
	$(BIN)/python benchmarks/bench_label.py

clean:
	rm -rf $(VENV) $(DEMO_OUT)
