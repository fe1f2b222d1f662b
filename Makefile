# Two commands for new users: `make demo` (the main job) and `make test` (the test suite).
# Both create .venv when missing and install the pinned CPU torch first so pip never pulls a
# multi-GB CUDA build. GPU users: `make test TORCH_SPEC="torch==2.13.0 --index-url <cuda index>"`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Off-screen MuJoCo rendering through OSMesa where it is installed (checked when the recipe runs,
# after sysdeps); without it MUJOCO_GL stays unset and the rendering tests skip with the reason.
GL_ENV = if [ -z "$$MUJOCO_GL" ] && ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
	export MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa; fi;

.PHONY: demo test install sysdeps bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) pyproject.toml constraints.txt
	$(PY) -m pip install $(TORCH_SPEC)
	$(PY) -m pip install -c constraints.txt -e ".[test,gpu]"
	touch $(STAMP)

install: sysdeps $(STAMP)

# Off-screen rendering on CPU needs OSMesa. Installed when we are root and it is missing;
# otherwise the rendering tests skip with a message saying so.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
		if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
			(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null) \
			|| echo "warning: could not install libosmesa6; rendering tests will be skipped"; \
		else echo "note: libosmesa6 missing and not root; rendering tests will be skipped"; fi; \
	fi

test: install
	$(GL_ENV) $(PY) -m pytest tests torchrl_mmppo

demo: install
	$(GL_ENV) $(PY) -m torchrl_mmppo train

bench: install
	$(PY) -m pip install -c constraints.txt -e ".[test,gpu,bench]"
	$(PY) benchmarks/bench_update.py --json benchmarks/results/bench_update.json
	$(PY) benchmarks/bench_env.py --json benchmarks/results/env.json
	$(PY) benchmarks/bench_train.py --json benchmarks/results/bench_train.json

clean:
	rm -rf $(VENV) build *.egg-info
