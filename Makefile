# Two commands do all set-up on a fresh machine:
#   make run    create .venv, install, train tiny STRL, its ANN twin and the DT, evaluate, report energy, export (runs/demo/)
#   make test   create .venv, install, run ruff (pyproject [tool.ruff]) and the test suite
#   make docs   the documentation site (docs/, mkdocs.yml) built with mkdocs --strict into site/
#   make readers-env, make nir-matrix  .venv-readers with every NIR reader (Spyx brings JAX) and the NIR reader matrix (docs/deploying.md)
#   make lava-env  build .venv-lava (Python 3.10, lava-nc 0.10.0, numpy<2, no torch) for the live
#                  bit-exactness tests of export/loihi/fixed_point.py; skipped (exit 0) without Python 3.10
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# torch==2.13.0 resolves from the local CPU wheel store on these machines.
TORCH_SPEC ?= torch==2.13.0
RUN_DIR ?= runs/demo

# lava-nc 0.10.0 needs Python 3.10 (docs/deploying.md). PY310 may be set; otherwise pyenv's 3.10,
# python3.10 on PATH, or pyenv's default location, whichever runs.
LAVA_VENV := .venv-lava
LAVA_STAMP := $(LAVA_VENV)/.installed
LAVA_SPEC := lava-nc==0.10.0 numpy<2 h5py
# lava-dl's netx loads the files of `strl-export --to netx`; --no-deps because it requires torch,
# which netx's fixed-point path does not use (export/loihi/lava/netx_run.py stubs lava-dl's torch-only modules).
LAVA_DL_SPEC := lava-dl==0.6.0
PY310 ?=
SINABS_SPEC := "sinabs==3.1.3" "pbr>=6"
# .venv-readers: every NIR reader of export/nir/readers.py, Spyx 1.0.0 (JAX, flax) included, for benchmarks/nir_matrix.py
READERS_VENV := .venv-readers
READERS_STAMP := $(READERS_VENV)/.installed

.PHONY: run test test-slow venv clean lava-env readers-env nir-matrix bench docs

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip uninstall -q -y strl 2>/dev/null || true  # the distribution's name before strl-snn
	$(BIN)/python -m pip install -q -e ".[test,maze2d,fast,ray]"
	# NeuroBench 2.3.0 for the energy cross-check: --no-deps skips numba, tonic, torchaudio (its metrics need only torch, numpy, tqdm, snntorch)
	$(BIN)/python -m pip install -q --no-deps "neurobench==2.3.0" "snntorch==1.0.0"
	# Norse 1.1.0, the second NIR reader the export tests check spike for spike (its deps torch, numpy, nir, nirtorch are above)
	$(BIN)/python -m pip install -q --no-deps "norse==1.1.0"
	# Sinabs 3.1.3, a third NIR reader the tests run: --no-deps because it pins nir<=1.0.4, which cannot read our
	# files (no v_reset), and pulls samna (hardware drivers) its NIR import does not use
	$(BIN)/python -m pip install -q --no-deps $(SINABS_SPEC)
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/python -m strl.demo --out $(RUN_DIR)
	$(BIN)/strl-energy report $(RUN_DIR)/strl-causal/best.pt --baseline $(RUN_DIR)/ann/best.pt --cache-dir $(RUN_DIR)/cache --plots $(RUN_DIR)/energy
	$(BIN)/strl-energy report $(RUN_DIR)/strl-causal/best.pt --baseline $(RUN_DIR)/dt/best.pt --allow-other-twin --cache-dir $(RUN_DIR)/cache --format md -o $(RUN_DIR)/energy/vs-dt.md --force
	$(BIN)/strl-export --to nir $(RUN_DIR)/strl-causal/best.pt -o $(RUN_DIR)/export/strl.nir --force
	$(BIN)/strl-export --to fixed-point $(RUN_DIR)/strl-causal/best.pt -o $(RUN_DIR)/export/fixed-point --force --verify --cache-dir $(RUN_DIR)/cache

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not slow"

# make docs: the documentation site (mkdocs.yml, docs/) built strictly (a warning, a broken link or
# anchor fails) into site/; the docs extra pins MkDocs and mkdocs-material
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): $(STAMP) pyproject.toml
	$(BIN)/python -m pip install -q -e ".[docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

lava-env:
	@if [ -f $(LAVA_STAMP) ] && $(LAVA_VENV)/bin/python -c "import lava.proc.lif.models, h5py, importlib.util as u; assert u.find_spec('lava.lib.dl.netx')" 2>/dev/null; then \
		$(LAVA_VENV)/bin/python -c "import strl.export.loihi.lava" 2>/dev/null || \
			$(LAVA_VENV)/bin/python -m pip install -q --no-deps -e . ; \
		echo "lava-env: $(LAVA_VENV) is up to date"; exit 0; fi; \
	py="$(PY310)"; \
	for cand in "$$(pyenv prefix 3.10 2>/dev/null | head -n1)/bin/python" python3.10 \
	            "$${PYENV_ROOT:-$$HOME/.pyenv}/versions/3.10.13/bin/python"; do \
		[ -n "$$py" ] && break; \
		if "$$cand" -c 'import sys; assert sys.version_info[:2] == (3, 10)' 2>/dev/null; then py="$$cand"; fi; \
	done; \
	if [ -z "$$py" ]; then \
		echo "lava-env: no Python 3.10 found (set PY310=...); the live Lava tests will be skipped"; exit 0; fi; \
	echo "lava-env: building $(LAVA_VENV) with $$py"; \
	rm -rf $(LAVA_VENV) && "$$py" -m venv $(LAVA_VENV) && \
	$(LAVA_VENV)/bin/python -m pip install -q --upgrade pip && \
	$(LAVA_VENV)/bin/python -m pip install -q $(foreach s,$(LAVA_SPEC),"$(s)") && \
	$(LAVA_VENV)/bin/python -m pip install -q --no-deps "$(LAVA_DL_SPEC)" && \
	$(LAVA_VENV)/bin/python -m pip install -q --no-deps -e . && \
	$(LAVA_VENV)/bin/python -c "import lava.proc.lif.models, lava.proc.dense.models" && \
	touch $(LAVA_STAMP)

readers-env: $(READERS_STAMP)

$(READERS_STAMP): pyproject.toml
	test -d $(READERS_VENV) || $(PY) -m venv $(READERS_VENV)
	$(READERS_VENV)/bin/python -m pip install -q --upgrade pip
	$(READERS_VENV)/bin/python -m pip install -q "$(TORCH_SPEC)"
	$(READERS_VENV)/bin/python -m pip install -q -e ".[test]"
	# Spyx 1.0.0 with its dependencies (JAX, flax, scipy); Rockpool 3.1.0 --no-deps (it pins nir<=1.0.4, like Sinabs)
	$(READERS_VENV)/bin/python -m pip install -q "spyx==1.0.0"
	$(READERS_VENV)/bin/python -m pip install -q --no-deps "snntorch==1.0.0" "norse==1.1.0" "rockpool==3.1.0" $(SINABS_SPEC)
	touch $(READERS_STAMP)

nir-matrix: readers-env
	$(READERS_VENV)/bin/python benchmarks/nir_matrix.py --spike-driven reports/results/sd-causal-walls/seed0/best.pt

bench: $(STAMP) lava-env
	# SpikingJelly 2.0.0, the training-step peer: --no-deps (it pulls torchvision and torchaudio, which the LIFNode does not use)
	$(BIN)/python -m pip install -q --no-deps "spikingjelly==2.0.0" "loguru>=0.7"
	$(BIN)/python benchmarks/bench_train.py --presets tiny small paper
	$(BIN)/python benchmarks/bench_decode.py
	$(BIN)/python benchmarks/bench_decode.py --presets tiny --episodes 16 --models spike-driven --repeats 3 --json benchmarks/results/decode_spike_driven.json
	$(BIN)/python benchmarks/bench_data.py
	$(BIN)/python benchmarks/bench_fixed_point.py
	$(BIN)/python benchmarks/bench_energy.py
	# one file with every figure, and its Markdown table (docs/speed.md links it)
	$(BIN)/python benchmarks/collect.py

clean:
	rm -rf $(VENV) $(LAVA_VENV) $(READERS_VENV) runs .pytest_cache site
