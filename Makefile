# Each target that needs the environment creates or reuses .venv, so on a fresh machine
# `make demo` and `make test` are the whole set-up.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,distributed,studies]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m garbi_hil.rig.demo

# Two workers, each taking whole test files: the suite mostly waits on real processes,
# sockets and time-outs, so two halve its time on two cores. Ports are picked free and
# leftover checks look only for their own test's marker, so workers cannot collide.
test: $(STAMP)
	$(BIN)/ruff check garbi_hil firmware_emulator tools tests bench studies
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --durations=15

bench: $(STAMP)
	$(BIN)/python -m bench.train_throughput
	$(BIN)/python -m bench.emulator_rate
	$(BIN)/python -m bench.link_latency --policy policies/garbi_target_reaching.npz --episodes 60
	$(BIN)/python -m bench.dive_rate --policy policies/garbi_target_reaching.npz --episodes 150 --realtime 20
	$(BIN)/python -m bench.log_summary

lint: $(STAMP)
	$(BIN)/ruff check garbi_hil firmware_emulator tools tests bench studies

clean:
	rm -rf $(VENV) build dist .pytest_cache .ruff_cache
