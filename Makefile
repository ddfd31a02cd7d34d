# FaceLight: every target creates or reuses the pinned virtual environment (.venv) first.
#   make sample      the main job on the embedded sample capture (set-up included), ending in
#                    sample_scenes/studio_small/report/index.html
#   make sample-full the same on the big sample (rendered first: 16-30 minutes of Cycles)
#   make test        the test suite (set-up included); .ci/run calls this same command
#   make extension   bundled wheels + one Blender extension zip per platform in dist/
PY = $(shell ./tools/venv.sh)
SAMPLE ?= sample_scenes/studio_small
SAMPLE_FULL ?= sample_scenes/sample

.PHONY: sample sample-full test extension venv clean

venv:
	@./tools/venv.sh >/dev/null

sample:
	@./tools/run_sample.sh "$(SAMPLE)" small

sample-full:
	@./tools/run_sample.sh "$(SAMPLE_FULL)" sample

test:
	@$(PY) -m pytest tests -q $(PYTEST_ARGS)

extension:
	@$(PY) tools/build_extension.py --out dist

clean:
	rm -rf dist wheels .pytest_cache tests/.pytest_cache
