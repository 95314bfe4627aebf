# The README's commands. `make install` sets everything up; `make test` runs the whole suite.
.PHONY: install test demo bench

install:
	./install.sh

test:
	.venv/bin/python -m pytest -q --durations=12 test

demo:
	.venv/bin/wing-inspect demo

bench:
	for b in bench/bench_*.py; do echo "== $$b"; .venv/bin/python $$b || exit 1; done
