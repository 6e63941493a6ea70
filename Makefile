# promptlam: two commands do everything.
#   make demo   set up, build, run the main job (outputs under runs/demo/)
#   make test   set up, check formatting and lints, run every test
# Both install what they need into git-ignored project folders (.deps, .venv)
# and are fast the second time.

CARGO ?= cargo

.PHONY: setup build build-release build-cuda docker docker-cuda gpu-check-prepare test demo fmt clippy science science-success

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --workspace --bins --locked

build-release: setup
	$(CARGO) build --workspace --bins --release --locked

# embed-server with candle's CUDA backend, compiled here without a GPU by the
# CUDA 13.0 toolkit in .deps/cuda (scripts/setup.sh). CUDA_COMPUTE_CAP is the
# GPU generation the kernels are built for: 90 (the default) builds sm_90a,
# which runs only on H100/H200-class GPUs; `nvidia-smi --query-gpu=compute_cap
# --format=csv` tells yours (e.g. `make build-cuda CUDA_COMPUTE_CAP=80` for an
# A100). Its own target folder, so it never invalidates the CPU build;
# CUDA_PROFILE=release for serving (target/cuda/release).
CUDA_COMPUTE_CAP ?= 90
CUDA_PROFILE ?= dev
CUDA_DIR := $(CURDIR)/.deps/cuda
CUDA_TARGET_DIR ?= target/cuda
CUDA_ENV = CUDA_HOME=$(CUDA_DIR) CUDA_PATH=$(CUDA_DIR) CUDA_ROOT=$(CUDA_DIR) \
	PATH="$(CUDA_DIR)/bin:$$PATH" CUDA_COMPUTE_CAP=$(CUDA_COMPUTE_CAP)

build-cuda: setup
	$(CUDA_ENV) $(CARGO) build -p embed-server --bin embed-server --features cuda \
		--locked --profile $(CUDA_PROFILE) --target-dir $(CUDA_TARGET_DIR)

# Docker images from the release binaries, no registry needed (README:
# Deploy with docker compose); DOCKER_BASE=debian:bookworm-slim uses a
# public base instead of the debootstrap one.
docker: build-release
	bash scripts/docker-images.sh target/release

docker-cuda:
	$(MAKE) build-cuda CUDA_PROFILE=release
	bash scripts/docker-images.sh --cuda $(CUDA_TARGET_DIR)/release

# The bundle for the GPU machine (README: GPU builds).
gpu-check-prepare:
	bash scripts/gpu-check.sh --prepare

fmt:
	$(CARGO) fmt --all -- --check

clippy: setup
	$(CARGO) clippy --workspace --all-targets --locked -- -D warnings

# End-to-end tests start the real binaries, so they are built first.
test: setup fmt clippy build build-cuda
	$(CARGO) test --workspace --locked

demo: build-release
	@bash scripts/demo.sh

# The paper's Fig. 4a trend at small scale (not part of CI; ~1-2 h on 2 cores).
science: build-release
	@bash scripts/science_check.sh probe

# Success rates: the ladder (expert, BC on true actions, random) beside LAPO
# with/without distractors, LAPO-Twin and LAPO+DINOv2 over 3 seeds (not part
# of CI; hours on 2 cores; resumable).
science-success: build-release
	@bash scripts/science_check.sh success
