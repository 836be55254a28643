# decent-vla: every target CI runs is here. `make help` lists them.
PY_VERSION := $(shell cat .python-version)
PYENV_PY := $(shell command -v pyenv >/dev/null 2>&1 && pyenv root)/versions/$(PY_VERSION)/bin/python
SYS_PY := $(if $(wildcard $(PYENV_PY)),$(PYENV_PY),python3.12)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: help install lock demo test test-fast test-runtimes fuzz lint proto proto-check bench bench-paper bench-peer gpu-smoke clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-14s %s\n", $$1, $$2}'

LOCK_UV := .dvla/lock-tools/bin/uv

# The lock is the whole resolution with hashes; nothing outside it is installed (--no-deps),
# and the project itself goes in last without a build sandbox (its setuptools is locked).
# The worked plugin examples (docs/plugins.md), each its own distribution, which the
# tests exercise as a user installs them.
EXAMPLES := $(sort $(dir $(wildcard examples/plugins/*/pyproject.toml)))

$(STAMP): pyproject.toml requirements.lock $(addsuffix pyproject.toml,$(EXAMPLES))
	@$(SYS_PY) deploy/lock.py --check
	$(SYS_PY) -m venv $(VENV)
	@echo "installing the locked environment (first use: about 4 min, 6 GB; torch is a CUDA build)"
	$(PY) -m pip install --quiet --disable-pip-version-check --require-hashes --no-deps \
	    -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(foreach e,$(EXAMPLES),$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e $(e) &&) true
	$(VENV)/bin/decent-vla setup
	touch $(STAMP)

install: $(STAMP) ## create .venv from requirements.lock (first use: a few minutes)

$(LOCK_UV):
	$(SYS_PY) -m venv .dvla/lock-tools
	.dvla/lock-tools/bin/pip install --quiet uv==0.13.15

lock: $(LOCK_UV) ## re-resolve requirements.lock from pyproject.toml (the only way it changes)
	$(SYS_PY) deploy/lock.py --uv $(LOCK_UV)

demo: $(STAMP) ## run a real federation on loopback: tiny SmolVLA, server + 2 sites
	$(VENV)/bin/decent-vla demo

test: $(STAMP) ## run the whole test suite (unit, component, loopback) but the runtimes' faults
	$(PY) -m pytest -q -p no:cacheprovider -m "not runtimes_slow"

test-fast: $(STAMP) ## unit and component tests only
	$(PY) -m pytest -q -p no:cacheprovider -m "not loopback and not runtimes_slow"

test-runtimes: $(STAMP) ## Flower and NVFlare deployments: equivalence, signals, a killed site, TLS (~20 min; CI runs it)
	$(PY) -m pytest -q -p no:cacheprovider -m runtimes_slow tests/runtimes --durations=0

fuzz: $(STAMP) ## the fuzz harness at length (5000 cases a target); failures join tests/fuzz/corpus
	DVLA_FUZZ_PROFILE=fuzz $(PY) -m pytest -q -p no:cacheprovider tests/fuzz

lint: $(STAMP) ## ruff and mypy
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check common server client experiment eval runtimes tiny tests bench examples
	$(VENV)/bin/mypy

proto: $(STAMP) ## regenerate the Python code of proto/dvla/v1
	$(PY) -m grpc_tools.protoc -Iproto --python_out=proto --pyi_out=proto \
	    --grpc_python_out=proto proto/dvla/v1/federation.proto

bench: $(STAMP) ## benchmarks: bf16 kernels, transport, strategies, launcher, runtimes, backend, hostile peers, links, privacy, lossless codecs (figures only)
	$(PY) bench/bf16_kernels.py
	$(PY) bench/transport.py
	$(PY) bench/strategies.py
	$(PY) bench/launcher.py
	$(PY) bench/runtimes.py --out bench/results/runtimes.md
	$(PY) bench/backend_overhead.py
	$(PY) bench/hostile.py
	$(PY) bench/link_round.py
	$(PY) bench/privacy.py --out bench/results/privacy.md
	$(PY) bench/codec_lossless.py --out bench/results/codec_lossless.md

bench-paper: $(STAMP) ## the paper's payloads (0.39 B, 1.62 B; the site path at 3.35 B) and the cost curves (an hour)
	$(PY) bench/transport.py --params 0.39e9 1.62e9 --rounds 3
	$(PY) bench/site_stream.py --params 3.35e9
	$(PY) bench/curves.py

bench-peer: $(STAMP) ## Flower 1.42 beside dvla at 100 M and 300 M, and behind emulated links (makes .dvla/flower-peer; ~20 GB RAM, 15-35 min)
	$(PY) bench/peer_flower.py
	$(PY) bench/link_round.py --flower --out bench/results/link_round.md

gpu-smoke: $(STAMP) ## on a CUDA machine: one loopback round per policy stand-in, step time and GPU memory
	$(PY) bench/gpu_smoke.py
	$(PY) bench/site_vs_lerobot_train.py --device cuda --policy smolvla pi05 groot --repeats 1 \
	    --align-rng on --out bench/results/site_vs_lerobot_train_cuda

clean: ## remove build outputs (keeps .venv)
	rm -rf build *.egg-info .pytest_cache .mypy_cache .ruff_cache
