# Two commands a fresh clone needs: `make demo` (set up + main job) and `make test` (set up + tests).
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed
PYTEST_ENV := ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-77}

.PHONY: setup demo test test-all bench weights refit-whitening reevaluate-weights evaluate-weights evaluate-held-out-sim evaluate-hku2 evaluate-validation evaluate-validation-spinning evaluate-world104 evaluate-world106 evaluate-livox offline-wheels clean

$(STAMP): requirements.txt constraints.txt setup.py
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -c constraints.txt -r requirements.txt
	$(PIP) install -q -c constraints.txt --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(VENV)/bin/salsa demo --out runs/demo

test: setup
	$(PYTEST_ENV) $(PY) -m pytest -m "not slow" test

test-all: setup
	$(PYTEST_ENV) $(PY) -m pytest test

# The shipped SALSA weights: three training stages (about 90, 100 and 55 min on the 2 CPU cores;
# each starts from the previous one's final.pt), fit the learned whitening on their frames
# (config/whitening.yaml), evaluate on the held-out and the validation sets, export salsa_core/weights/salsa.pt with the figures in its metadata.
# Each stage resumes its own run folder, so `make weights` after a stop (Ctrl-C, or TRAIN_FLAGS="--time-limit SECONDS",
# which exits 75 when the limit ends a stage) continues where it stopped.
TRAIN_RUN ?= runs/train_salsa_stage3
TRAIN_FLAGS ?=
CHECKPOINT ?= $(TRAIN_RUN)/salsa_pca.pt
EVAL_OUT ?= runs/eval
# Entries per query that SpectralGV re-ranks in the evaluations (20: the field's protocol; the README's top-50 rows: RERANK_TOP=50)
RERANK_TOP ?= 20
EVAL_FLAGS = --rerank --rerank-top $(RERANK_TOP) --verify
HELD_OUT_SIM := --sim-preset demo --step 4 --set route.duration_s=360 --map-duration 180
EVAL_SETS := world101_vlp16 world102_hdl64 world0_demo hku2_livox hku2_livox_merged4 hku2_livox_merged4_livox_config validation_world103_os1_128 validation_world105_vlp16 validation_world104_livox validation_world104_livox_merged4 validation_world104_livox_merged4_livox_config

weights: setup
	$(VENV)/bin/salsa train --config config/train_salsa.yaml --out runs/train_salsa --resume $(TRAIN_FLAGS)
	$(VENV)/bin/salsa train --config config/train_salsa_stage2.yaml --out runs/train_salsa_stage2 --resume $(TRAIN_FLAGS)
	$(VENV)/bin/salsa train --config config/train_salsa_stage3.yaml --out $(TRAIN_RUN) --resume $(TRAIN_FLAGS)
	$(VENV)/bin/salsa fit-pca $(TRAIN_RUN)/checkpoints/final.pt --config config/whitening.yaml --out $(CHECKPOINT)
	$(MAKE) evaluate-weights evaluate-validation CHECKPOINT=$(CHECKPOINT)
	$(VENV)/bin/salsa export-weights $(CHECKPOINT) --out salsa_core/weights/salsa.pt $(foreach set,$(EVAL_SETS),--evaluation $(EVAL_OUT)/$(set)/retrieval.json)

# The shipped weights' whitening fitted again (config/whitening.yaml) on the training stages' frames,
# without training; then evaluated and exported as the shipped file (the network's tensors unchanged).
WHITENED ?= runs/whitening/salsa_learned.pt
refit-whitening: setup
	$(VENV)/bin/salsa fit-pca salsa_core/weights/salsa.pt --config config/whitening.yaml --out $(WHITENED)
	$(MAKE) evaluate-weights evaluate-validation CHECKPOINT=$(WHITENED)
	$(VENV)/bin/salsa export-weights $(WHITENED) --out salsa_core/weights/salsa.pt $(foreach set,$(EVAL_SETS),--evaluation $(EVAL_OUT)/$(set)/retrieval.json)

# The shipped weights evaluated again (after a change to retrieval, re-ranking or the sets), their
# metadata's figures replaced by the new ones; the weights themselves stay as they are.
reevaluate-weights: setup
	$(MAKE) evaluate-weights evaluate-validation CHECKPOINT=salsa_core/weights/salsa.pt
	$(VENV)/bin/salsa export-weights salsa_core/weights/salsa.pt --out salsa_core/weights/salsa.pt $(foreach set,$(EVAL_SETS),--evaluation $(EVAL_OUT)/$(set)/retrieval.json)

# The held-out evaluation sets: simulated worlds 101, 102 and the demo world 0, and the real Livox sequence hku2.
evaluate-weights: evaluate-held-out-sim evaluate-hku2

evaluate-held-out-sim: setup
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 101 --sensor vlp16 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/world101_vlp16
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 102 --sensor hdl64 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/world102_hdl64
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/world0_demo

evaluate-hku2: setup
	$(VENV)/bin/salsa evaluate ../shared/data/hku2 --map-duration 86.9 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/hku2_livox
	$(VENV)/bin/salsa evaluate ../shared/data/hku2 --map-duration 86.9 --accumulate 4 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/hku2_livox_merged4
	$(VENV)/bin/salsa evaluate ../shared/data/hku2 --map-duration 86.9 --accumulate 4 $(EVAL_FLAGS) --config config/pipeline_livox.yaml --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/hku2_livox_merged4_livox_config

# Validation sets for choosing between training runs and re-ranking settings: world seeds 103, 105
# and 104 (never trained on, and not among the evaluation sets above), with the held-out os1_128
# sensor, the 16-beam one and the Livox-like one (also as the pipeline describes it with config/pipeline_livox.yaml:
# each cloud merged from its last 4 sweeps). The evaluation sets are only reported, never chosen on.
evaluate-validation: evaluate-validation-spinning evaluate-world104

evaluate-validation-spinning: setup
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 103 --sensor os1_128 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world103_os1_128
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 105 --sensor vlp16 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world105_vlp16

evaluate-world104: setup
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 104 --sensor livox_avia $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world104_livox
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 104 --sensor livox_avia --accumulate 4 $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world104_livox_merged4
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 104 --sensor livox_avia --accumulate 4 $(EVAL_FLAGS) --config config/pipeline_livox.yaml --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world104_livox_merged4_livox_config

# A second Livox-like validation world (seed 106, never trained on), for choices that concern Livox-style scanners.
evaluate-world106: setup
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 106 --sensor livox_avia $(EVAL_FLAGS) --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world106_livox
	$(VENV)/bin/salsa evaluate $(HELD_OUT_SIM) --seed 106 --sensor livox_avia --accumulate 4 $(EVAL_FLAGS) --config config/pipeline_livox.yaml --checkpoint $(CHECKPOINT) --out $(EVAL_OUT)/validation_world106_livox_merged4_livox_config

# The Livox-like sets: the validation worlds 104 and 106 to choose on, and hku2 to report (config/train_salsa_livox*.yaml).
evaluate-livox: evaluate-hku2 evaluate-world104 evaluate-world106

bench: setup
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

# Wheels, at this venv's versions, of the packages that a machine with PyTorch but no network
# lacks for training (tools/train_on_offline_gpu.sh), for its Python (OFFLINE_PYTHON) on x86-64 Linux, into a fresh .whl/.
OFFLINE_PYTHON ?= 3.12
OFFLINE_PACKAGES := annotated-doc|annotated-types|apsw|backports.zstd|kiss-icp|lz4|natsort|pydantic|pydantic-settings|pydantic_core|pyquaternion|python-dotenv|rosbags|ruamel.yaml|typer|typing-inspection
offline-wheels: setup
	rm -rf .whl
	$(PIP) download -q --no-deps --only-binary=:all: --python-version $(OFFLINE_PYTHON) --implementation cp \
		--platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl \
		$$($(PIP) freeze | grep -iE '^($(OFFLINE_PACKAGES))==')

clean:
	rm -rf $(VENV) runs build install log
