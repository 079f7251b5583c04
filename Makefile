# Every target sets up its own virtual environment from nothing (.venv), torch first. From PyPI,
# `pip install torch==2.13.0` on Linux is the CUDA build (several GB with its CUDA libraries). A machine
# without nvidia-smi takes the CPU-only build from PyTorch's CPU index instead, if that index answers within
# 3 s (tools/torch_index.sh); TORCH_INDEX= forces pip's own index, TORCH_INDEX=URL another:
#   make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu
# `make setup` says which build it chose and why, and how much room torch and its libraries take.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
EXTRAS ?= tests,cluster,docs,deploy
TORCH ?= torch==2.13.0
TORCH_INDEX ?= auto

.PHONY: setup setup-fetch test test-slow lint type docs train reproduce demo compare relabel-fix dynamics-check diagnose bench pictures clean

# setuptools: torch 2.13 declares setuptools>=77.0.3 and a fresh CPython 3.11 venv has 65, which pip check
# would report. pip check last: the ranges declared in setup.cfg fit together, every requirement is met.
$(BIN)/.installed: setup.cfg pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q --upgrade "setuptools>=77.0.3"
	index=$$(TORCH_INDEX="$(TORCH_INDEX)" sh tools/torch_index.sh) && $(BIN)/pip install -q "$(TORCH)" $${index:+--index-url "$$index"}
	$(BIN)/pip install -q -e ".[$(EXTRAS)]"
	$(BIN)/pip check
	@$(BIN)/python -c "import torch; print('torch', torch.__version__, 'CUDA ' + torch.version.cuda if torch.version.cuda else 'CPU-only', 'build')"
	@du -sch $(VENV)/lib/python*/site-packages/torch $(VENV)/lib/python*/site-packages/nvidia $(VENV)/lib/python*/site-packages/triton 2>/dev/null | tail -1 | sed 's/total/on disk: torch and its CUDA libraries (if any)/'
	touch $@

setup: $(BIN)/.installed

# A second venv for gymnasium-robotics' Fetch tasks (mujoco < 3.12; the UR3 tasks run there too):
#   .venv-fetch/bin/python -m sb3_conther.study run studies/fetch.yml
setup-fetch:
	$(MAKE) setup VENV=.venv-fetch EXTRAS=tests,cluster,fetch

test: setup
	$(BIN)/python -m pytest -n 2 --dist loadfile -q

test-slow: setup
	$(BIN)/python -m pytest -m slow -q

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

type: setup
	$(BIN)/mypy sb3_conther envs

# The API reference from the docstrings (docs/api), warnings as errors as in tests/test_docs.py:
# build/docs/html/index.html. -E reads every page again: a build reusing the last one's pages would
# not repeat their warnings, and would pass.
docs: setup
	$(BIN)/sphinx-build -E -W --keep-going -b html docs/api build/docs/html

# The main job: CONTHER-v1 on UR3Reach-v0, the paper's protocol (epochs of 50 episodes, each
# followed by 40 gradient steps; 10 validation episodes per epoch), one seed, with a progress bar.
# It stops once final-step success has been 1.0 for 3 epochs in a row, else at the paper's 25 epochs.
# Interrupted (even by kill -9), the same command continues from the last finished epoch. It ends by
# filming 100 steps of the trained policy offscreen (rl_zoo3 record_video): runs/main/videos/*/*.mp4.
train: setup
	$(BIN)/python -m sb3_conther.compare --env UR3Reach-v0 --variants conther_v1 --seeds 0 --threads 1 --progress --stop-when-solved 3 --out runs/main --video 100

# The same run to the paper's full budget of 25 epochs.
reproduce: setup
	$(BIN)/python -m sb3_conther.compare --env UR3Reach-v0 --variants conther_v1 --seeds 0 --threads 1 --progress --out runs/reproduce

# The committed trained agent (demo/: CONTHER-v1 on UR3Reach-v0, seed 0, the paper's 25 epochs) plays
# 150 deterministic steps, three goals, filmed offscreen by rl_zoo3's record_video: runs/demo/*.mp4.
demo: setup
	$(BIN)/python -m sb3_conther record_video --algo conther --env UR3Reach-v0 -f demo -n 150 --seed 0 -o runs/demo --no-render
	@ls runs/demo/*.mp4
	@$(BIN)/python demo/goals.py

# The studies behind docs/results.md, each declared once in studies/*.yml; a study resumes where it
# stopped, and `python -m sb3_conther.study report studies/<name>.yml` redraws its tables from the CSVs.
# The paper's comparison: its five variants and SB3's TD3 + HER, three seeds, UR3Reach-v0.
compare: setup
	$(BIN)/python -m sb3_conther.study run studies/reach.yml

# The five variants after the relabelling fix, seed 0, paper budget, on 0.1.0's ideal servo.
relabel-fix: setup
	$(BIN)/python -m sb3_conther.study run studies/relabel_fix.yml

# CONTHER-v1 against its window of one, UR3Reach-v0's real-arm dynamics, 8 epochs, seed 0.
dynamics-check: setup
	$(BIN)/python -m sb3_conther.study run studies/dynamics_check.yml

# How much of the motion the last step leaves unknown, per task and dynamics setting (docs/diagnose.md).
diagnose: setup
	$(BIN)/python -m conther_envs.diagnose --out docs/diagnose.md

bench: setup
	$(BIN)/python benchmarks/buffer.py
	$(BIN)/python benchmarks/update.py
	$(BIN)/python benchmarks/env.py

pictures: setup
	$(BIN)/python -m conther_envs.render_scene --task all

clean:
	rm -rf $(VENV) build dist *.egg-info
