# Quick start: `make demo` (the whole pipeline on small defaults) and `make test`.
VENV := .venv
STAMP := $(VENV)/.installed
export HF_HUB_OFFLINE := 1
export SVT_LOG := 1

.PHONY: demo test reproduce bench clean

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh

demo: $(STAMP)
	bash scripts/demo.sh

# Two pytest workers, one test module each at a time (module fixtures built once; the Ray tests
# share one worker): most tests run one single-threaded simulator or a tiny model, so the suite
# used one of the 2 cores (user time 0.89x wall). TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

reproduce: $(STAMP)
	bash scripts/reproduce.sh

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/sim.py
	$(VENV)/bin/python benchmarks/world_model.py
	$(VENV)/bin/python benchmarks/scale.py

clean:
	rm -rf outputs
