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

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

reproduce: $(STAMP)
	bash scripts/reproduce.sh

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/sim.py
	$(VENV)/bin/python benchmarks/world_model.py
	$(VENV)/bin/python benchmarks/scale.py

clean:
	rm -rf outputs
