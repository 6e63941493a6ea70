# promptlam: two commands do everything.
#   make demo   set up, build, run the main job (outputs under runs/demo/)
#   make test   set up, check formatting and lints, run every test
# Both install what they need into git-ignored project folders (.deps, .venv)
# and are fast the second time.

CARGO ?= cargo

.PHONY: setup build build-release test demo fmt clippy science science-success

setup:
	@bash scripts/setup.sh

build: setup
	$(CARGO) build --workspace --bins --locked

build-release: setup
	$(CARGO) build --workspace --bins --release --locked

fmt:
	$(CARGO) fmt --all -- --check

clippy: setup
	$(CARGO) clippy --workspace --all-targets --locked -- -D warnings

# End-to-end tests start the real binaries, so they are built first.
test: setup fmt clippy build
	$(CARGO) test --workspace --locked

demo: build-release
	@bash scripts/demo.sh

# The paper's Fig. 4a trend at small scale (not part of CI; ~1-2 h on 2 cores).
science: build-release
	@bash scripts/science_check.sh probe

# Success rates of LAPO with/without distractors, LAPO-Twin and the baselines
# (tiny random models) over 3 seeds (not part of CI; ~2 h on 2 cores; resumable).
science-success: build-release
	@bash scripts/science_check.sh success
