# Set-up and everyday commands. PYTHON may point at a virtualenv's interpreter.
PYTHON ?= python3
PIP := $(PYTHON) -m pip
DEMO_DIR ?= demo_out
EXAMPLE_DIR ?= example_out
METHODS ?= baseline,fpfh_0.02,fpfh_0.10,predator_0.025,predator_0.08,combined,ours

.PHONY: install test test-quick fuzz demo demo-example bench experiments clean train-predator-real

install:
	bash .ci/install_system_deps.sh
	$(PIP) install --upgrade pip
	# CPU build of torch, pinned before anything can pull a CUDA build
	$(PIP) install torch==2.13.0
	# compat mode puts the checkout on sys.path, so Hydra can find our hydra_plugins namespace package
	$(PIP) install --config-settings editable_mode=compat -e '.[test,text]'

# the whole suite, one worker process per core (a test file stays on one worker, so its
# module fixtures are built once)
test:
	$(PYTHON) -m pytest -q -n auto --dist loadfile

# the inner loop (about two minutes on 2 cores): input handling, matching, repair, metrics, the
# stage's rules; a test file joins it with `pytestmark = pytest.mark.quick`
test-quick:
	$(PYTHON) -m pytest -q -n auto -m quick

# the property-based fuzz suite with many more examples and fresh randomness (make test runs 20
# derandomised examples of each property)
fuzz:
	REFOBJ_FUZZ_EXAMPLES=$${REFOBJ_FUZZ_EXAMPLES:-500} REFOBJ_FUZZ_RANDOM=1 $(PYTHON) -m pytest -q tests/test_fuzz.py

demo: $(DEMO_DIR)/room0_like/scene-v2
	$(PYTHON) -m conceptgraphs_refobj.map dataset=$(DEMO_DIR)/room0_like stride=4 out=$(DEMO_DIR)/map.pkl.gz
	$(PYTHON) -m conceptgraphs_refobj.refine map=$(DEMO_DIR)/map.pkl.gz refs=$(DEMO_DIR)/room0_like/refs dataset=$(DEMO_DIR)/room0_like out=$(DEMO_DIR)/map_refined.pkl.gz overwrite=true render=$(DEMO_DIR)/before_after.png obj_json=$(DEMO_DIR)/obj_json_refined.json hydra.run.dir=$(DEMO_DIR)/run hydra.output_subdir=null
	$(PYTHON) -m conceptgraphs_refobj.eval.placements refined=$(DEMO_DIR)/map_refined.pkl.gz truth=$(DEMO_DIR)/room0_like/refs/truth.yaml map=$(DEMO_DIR)/map.pkl.gz gt=$(DEMO_DIR)/room0_like
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(DEMO_DIR)/map.pkl.gz gt=$(DEMO_DIR)/room0_like out=$(DEMO_DIR)/metrics_before.json hydra.run.dir=$(DEMO_DIR)/run_eval hydra.output_subdir=null > $(DEMO_DIR)/metrics_before.txt
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(DEMO_DIR)/map_refined.pkl.gz gt=$(DEMO_DIR)/room0_like out=$(DEMO_DIR)/metrics_after.json hydra.run.dir=$(DEMO_DIR)/run_eval hydra.output_subdir=null
	$(PYTHON) -m conceptgraphs_refobj.eval.compare before=$(DEMO_DIR)/metrics_before.json after=$(DEMO_DIR)/metrics_after.json

# the default scene, rendered once and cached: 400 frames at half Replica resolution (100 mapped);
# the stamp names the scene's version, so a cache rendered by an older version is rendered again
$(DEMO_DIR)/room0_like/scene-v2:
	rm -rf $(DEMO_DIR)/room0_like
	$(PYTHON) -m conceptgraphs_refobj.synth out=$(DEMO_DIR)/room0_like scene=room0_like seed=0 frames=400 scale=0.5
	touch $@

# the small hand-made example: a map with partial objects, a distractor chair, and its ground truth
demo-example:
	$(PYTHON) -m conceptgraphs_refobj.synth.example out=$(EXAMPLE_DIR)
	$(PYTHON) -m conceptgraphs_refobj.refine map=$(EXAMPLE_DIR)/map.pkl.gz refs=$(EXAMPLE_DIR)/refs out=$(EXAMPLE_DIR)/map_refined.pkl.gz overwrite=true render=$(EXAMPLE_DIR)/before_after.png hydra.run.dir=$(EXAMPLE_DIR)/run hydra.output_subdir=null
	$(PYTHON) -m conceptgraphs_refobj.eval.placements refined=$(EXAMPLE_DIR)/map_refined.pkl.gz truth=$(EXAMPLE_DIR)/truth.yaml refs=$(EXAMPLE_DIR)/refs
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(EXAMPLE_DIR)/map.pkl.gz gt=$(EXAMPLE_DIR)/gt.npz out=$(EXAMPLE_DIR)/metrics_before.json hydra.run.dir=$(EXAMPLE_DIR)/run_eval hydra.output_subdir=null > $(EXAMPLE_DIR)/metrics_before.txt
	$(PYTHON) -m conceptgraphs_refobj.evaluate pred=$(EXAMPLE_DIR)/map_refined.pkl.gz gt=$(EXAMPLE_DIR)/gt.npz out=$(EXAMPLE_DIR)/metrics_after.json hydra.run.dir=$(EXAMPLE_DIR)/run_eval hydra.output_subdir=null
	$(PYTHON) -m conceptgraphs_refobj.eval.compare before=$(EXAMPLE_DIR)/metrics_before.json after=$(EXAMPLE_DIR)/metrics_after.json

bench:
	$(PYTHON) bench/real_scan.py
	$(PYTHON) bench/pose_accuracy.py
	$(PYTHON) bench/stage_perf.py --mapper
	$(PYTHON) bench/map_io.py
	$(PYTHON) bench/scannet_scenes.py

# PREDATOR on real cross-scan object pairs (issue: gravity-aware registration): the pairs of the
# training rooms and of the held-out rooms (validation), then about 100 minutes of training on
# one CPU core, fine-tuning the shipped model, yaw-only poses; then the real-pairs benchmark
SCANS ?= ../shared/data/scannet_scenes
TRAIN_DIR ?= runs/predator_real
train-predator-real:
	mkdir -p $(TRAIN_DIR)
	$(PYTHON) -m conceptgraphs_refobj.training.pairs scans=$(SCANS) out=$(TRAIN_DIR)/real_train.npz rooms=train
	$(PYTHON) -m conceptgraphs_refobj.training.pairs scans=$(SCANS) out=$(TRAIN_DIR)/real_heldout.npz rooms=held_out
	$(PYTHON) -m conceptgraphs_refobj.training.predator out=$(TRAIN_DIR) \
		init=conceptgraphs_refobj/registration/predator/weights/small_refobj.pt \
		real_pairs=$(TRAIN_DIR)/real_train.npz p_real=0.6 rotation=yaw \
		val_real=$(TRAIN_DIR)/real_heldout.npz val_pairs=54 iterations=9000 lr_step=3000 val_every=1000 \
		log_every=100 threads=1 minutes=105 seed=0
	$(PYTHON) bench/predator_vs_fpfh.py --real-only --new-weights $(TRAIN_DIR)/best.pt

# the paper's grid on both synthetic scenes (cached in experiments/), then its tables and figures
# (METHODS= chooses the methods: make experiments METHODS=baseline,ours)
experiments:
	$(PYTHON) -m conceptgraphs_refobj.experiment -m scene=room0_like,room2_like stride=1,4,8 method=$(METHODS) work_dir=experiments
	$(PYTHON) -m conceptgraphs_refobj.aggregate work_dir=experiments

clean:
	rm -rf $(DEMO_DIR) $(EXAMPLE_DIR) outputs multirun experiments data .pytest_cache
