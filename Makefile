# Set-up and everyday commands. PYTHON may point at a virtualenv's interpreter.
PYTHON ?= python3
PIP := $(PYTHON) -m pip
DEMO_DIR ?= demo_out

.PHONY: install test demo bench clean

install:
	bash .ci/install_system_deps.sh
	$(PIP) install --upgrade pip
	# CPU build of torch, pinned before anything can pull a CUDA build
	$(PIP) install torch==2.13.0
	# compat mode puts the checkout on sys.path, so Hydra can find our hydra_plugins namespace package
	$(PIP) install --config-settings editable_mode=compat -e '.[test,text]'

test:
	$(PYTHON) -m pytest -q

demo:
	$(PYTHON) -m conceptgraphs_refobj.synth.example out=$(DEMO_DIR)
	$(PYTHON) -m conceptgraphs_refobj.refine map=$(DEMO_DIR)/map.pkl.gz refs=$(DEMO_DIR)/refs out=$(DEMO_DIR)/map_refined.pkl.gz overwrite=true render=$(DEMO_DIR)/before_after.png hydra.run.dir=$(DEMO_DIR)/run
	$(PYTHON) -m conceptgraphs_refobj.synth.truth $(DEMO_DIR)
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(DEMO_DIR)/map.pkl.gz gt=$(DEMO_DIR)/gt.npz out=$(DEMO_DIR)/metrics_before.json hydra.run.dir=$(DEMO_DIR)/run_eval
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(DEMO_DIR)/map_refined.pkl.gz gt=$(DEMO_DIR)/gt.npz out=$(DEMO_DIR)/metrics_after.json hydra.run.dir=$(DEMO_DIR)/run_eval

bench:
	$(PYTHON) bench/pose_accuracy.py

clean:
	rm -rf $(DEMO_DIR) outputs multirun .pytest_cache
