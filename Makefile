# Two commands on a fresh machine:  `make demo` (the main job) and `make test`.
PY ?= python3

.PHONY: install demo test bench-fit

install:
	$(PY) -m pip install -q -e '.[dev,baselines]'
	# the compiled ROSCO controller: the wheel without its (WISDEM/OpenMDAO/jupyter) dependencies
	$(PY) -m pip install -q --no-deps 'rosco==2.10.6'

demo: install
	$(PY) -m service.cli run examples/controller_mf.yaml

test: install
	$(PY) -m pytest -q

bench-fit: install
	$(PY) -m benchmarks.fit
