# Every target installs what it needs first: `setup` makes .venv and installs the project
# (editable) with its test extras; it reruns only when pyproject.toml changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
POKE   := $(BIN)/poke

.PHONY: setup test test-fast reconstruct memorize grasp bench-memorize ablation-memorize status bench bench-discovery bench-recon bench-seeds bench-scenes bench-calibration bench-determinism ablation clean-venv

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	@touch $(STAMP)

test: setup
	$(BIN)/python -m pytest

test-fast: setup
	$(BIN)/python -m pytest -m "not slow"

# The main job on the embedded default config: the whole DAG up to `evaluate`, then its table.
reconstruct: setup
	$(POKE) run evaluate $(ARGS) && cat "$$($(POKE) show evaluate --path)"/tables/reconstruction.md

# The paper's second half on the default: test scenes, the synthetic set rendered from the
# meshes, PVNet, poses in the test images, then the memorization table.
memorize: setup
	$(POKE) run evaluate_memorization $(ARGS) && cat "$$($(POKE) show evaluate_memorization --path)"/tables/memorization.md

# Grasps planned on the meshes, executed in the simulated test scenes at the estimated poses,
# scored beside the oracle's (true models at true poses): the grasp table.
grasp: setup
	$(POKE) run evaluate_grasp $(ARGS) && cat "$$($(POKE) show evaluate_grasp --path)"/tables/grasp.md

# Times each memorization stage (forced reruns of synthesize, train_pvnet, estimate_pose).
bench-memorize: setup
	$(BIN)/python bench/memorization.py $(ARGS)

# PVNet trained on the synthetic set only, the recorded frames only, and both: the table.
ablation-memorize: setup
	@$(BIN)/python bench/memorization_ablation.py $(ARGS)

status: setup
	$(POKE) status $(ARGS)

bench: setup
	$(BIN)/python bench/engine.py

bench-discovery: setup
	$(BIN)/python bench/discovery.py --json bench/out/discovery.json

bench-recon: setup
	$(BIN)/python bench/recon_speed.py $(ARGS)

bench-seeds: setup
	$(BIN)/python bench/seed_spread.py $(ARGS)

# The DAG over the 12 generated report scenes: poking, discovery, every per-object figure.
bench-scenes: setup
	$(BIN)/python bench/scenes.py $(ARGS)

bench-calibration: setup
	$(BIN)/python bench/calibration.py $(ARGS)

# `reconstruct --force` three times on the default, and whether the checkpoints' bytes agree.
bench-determinism: setup
	$(BIN)/python bench/determinism.py $(ARGS)

ablation: setup
	@$(BIN)/python bench/ablation.py $(ARGS)

clean-venv:
	rm -rf $(VENV)
