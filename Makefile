# Two commands: `make run` (set-up + quickstart job) and `make test` (set-up + tests).
PY := .venv/bin/python

.PHONY: setup run test
setup:
	bash scripts/bootstrap.sh

run: setup
	$(PY) -m nativemem_rl.cli quickstart --out runs/quickstart
	$(PY) -m nativemem_rl.cli pipeline --task PutBackBlock-v1 --preset tiny --out runs/quickstart/pipeline
	$(PY) -m nativemem_rl.cli eval --policy runs/quickstart/pipeline/stage2/model --task PutBackBlock-v1 \
		--episodes 4 --num-envs 2 --out runs/quickstart/eval
	$(PY) -m nativemem_rl.cli experiment --suite table1 --tasks PutBackBlock-v1 --models models --episodes 4 \
		--num-envs 2 --out runs/quickstart/shipped --no-progress

# two xdist workers, one per core; a module's tests stay on one worker (loadscope), so its module fixtures are
# built once; tests/conftest.py shares the session's tiny pipeline run between the workers; the 25 slowest
# tests are listed at the end
test: setup
	$(PY) -m pytest -q -n 2 --dist loadscope --durations=25 tests
