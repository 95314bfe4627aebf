# The README's commands. `make install` sets everything up; `make test` runs the linter and the whole test suite.
.PHONY: install lint test demo bench

install:
	./install.sh

lint:
	.venv/bin/ruff check .

test: lint
	.venv/bin/python -m pytest -q --durations=12 test

demo:
	.venv/bin/wing-inspect demo

bench:
	for b in bench/bench_*.py; do echo "== $$b"; .venv/bin/python $$b || exit 1; done
