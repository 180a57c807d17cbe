# User entry points. Every target installs the project first (into .venv) if needed.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export XDG_RUNTIME_DIR ?= /tmp

EPISODES ?= 50
PERCEPTION ?= exact
PERCEPTION_MODEL ?=
SEED ?= 0
SCENARIO ?= overtake
DRIVER ?= expert
DEVICE ?= auto
REALTIME ?= 1

.PHONY: install demo test test-fast lint bench drive scenario-table record mcap-summary push pull clean \
	pretrain finetune evaluate reproduce report expert-demo

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip -q
	$(PY) -m pip install -e ".[dev]"
	touch $(STAMP)

## The main job: the quick end-to-end pipeline on Overtake (record demonstrations with the
## surrogate human, pretrain PTA, fine-tune with PTA-RLHG, test protocol, report), on a local Ray.
demo: install
	$(PY) -m evaluation.study --profile=demo --device=$(DEVICE) \
		$(if $(filter command line,$(origin SCENARIO)),--scenarios='[$(SCENARIO)]')

## The whole study as a resumable Ray sweep (RAY_ADDRESS=... for a cluster):
## make reproduce PROFILE=quick|paper
PROFILE ?= quick
reproduce: install
	$(PY) -m evaluation.study --profile=$(PROFILE) --device=$(DEVICE)

## Table II and the paper's figures from the runs under RUNS:
## make report RUNS=outputs/study-quick OUT=reports/study-quick
RUNS ?= outputs
report: install
	$(PY) -m evaluation.report --runs=$(RUNS) --protocol=$(PROTOCOL) --out=$(if $(filter command line,$(origin OUT)),$(OUT),reports/latest)

## Both scenarios driven by the scripted expert (what make demo was before the pipeline existed).
expert-demo: install
	$(PY) -m scenarios.drive --scenario=overtake --driver=expert --episodes=$(EPISODES) --seed=$(SEED)
	$(PY) -m scenarios.drive --scenario=left_turn --driver=expert --episodes=$(EPISODES) --seed=$(SEED)

## One scenario, one driver: make drive SCENARIO=left_turn DRIVER=zero EPISODES=50
drive: install
	$(PY) -m scenarios.drive --scenario=$(SCENARIO) --driver=$(DRIVER) --episodes=$(EPISODES) --seed=$(SEED)

## Record guided episodes into a LeRobot dataset (appends if it exists); EPISODES left out: the
## scenario recipe's count (20 on overtake, 100 on the left turn), with its training traffic:
## make record SCENARIO=overtake GUIDE=surrogate DATASET=datasets/overtake-demos
GUIDE ?= surrogate
DATASET ?= datasets/$(SCENARIO)-demos
given = $(filter command line environment,$(origin $(1)))
record: install
	$(PY) -m pipeline.record --scenario=$(SCENARIO) --guide=$(GUIDE) --dataset=$(DATASET) --seed=$(SEED) --realtime_factor=$(REALTIME) \
		$(if $(call given,EPISODES),--episodes=$(EPISODES))

## Summarise an MCAP recording log: make mcap-summary LOG=datasets/overtake-demos/logs/<run>.mcap
mcap-summary: install
	$(PY) -m pipeline.mcap_log $(LOG)

## Behaviour cloning of the paper's TEBC (POLICY=tebc, the default) or BC (POLICY=bc) with the
## dataset's scenario recipe (both scenarios: the object-level actors), or of one actor kind
## (POLICY=pta|cnn|objects|pooled); STEPS left out: the recipe's 4000. PERCEPTION_MODEL=<make
## perception's folder> bundles that model into the checkpoint; PERCEPTION=learned also clones
## on its detections instead of the simulator's object list:
## make pretrain DATASET=datasets/overtake-demos OUT=outputs/overtake/tebc
POLICY ?= tebc
OUT ?= outputs/$(SCENARIO)/$(POLICY)
pretrain: install
	$(PY) -m pipeline.pretrain --dataset=$(DATASET) --policy=$(POLICY) --out=$(OUT) --seed=$(SEED) --device=$(DEVICE) \
		$(if $(call given,STEPS),--steps=$(STEPS)) --perception=$(PERCEPTION) $(if $(PERCEPTION_MODEL),--perception_model=$(PERCEPTION_MODEL))

## Online fine-tuning. DEMOS: the demonstrations the method preloads (read only); the run's
## episodes go to a dataset of its own (DATASET, default datasets/<scenario>-<method>-s<seed>;
## a dataset holding demonstrations is refused unless APPEND_TO_DEMOS=1). RESUME=1 continues:
## make finetune SCENARIO=overtake METHOD=pta-rlhg INIT=outputs/overtake/tebc DEMOS=datasets/overtake-demos EPISODES=500 SEED=0
## METHOD: the paper's pta-rlhg, pta-rl, pa-rlhg, hug-rl, rlfd or td3 (the guided ones learn from
## takeovers only), or dagger - DAgger (scripted labeller), a reference beyond the paper on the
## left turn only (the surrogate labels every step, at other speeds too; the actor is re-cloned).
METHOD ?= pta-rlhg
INIT ?=
RESUME ?= 0
DEMOS ?= datasets/$(SCENARIO)-demos
APPEND_TO_DEMOS ?= 0
## The scenario's recipe (pipeline/recipes.py) sets the rest; OBSERVATION=frames fine-tunes the
## pixel actor instead of the object-level one (INIT from POLICY=pta or cnn). PERCEPTION=learned
## drives and replays with the perception model bundled in INIT (or PERCEPTION_MODEL).
FT_EPISODES ?= $(if $(filter command line,$(origin EPISODES)),$(EPISODES),500)
finetune: install
	$(PY) -m pipeline.finetune --scenario=$(SCENARIO) --method=$(METHOD) $(if $(OBSERVATION),--observation=$(OBSERVATION)) $(if $(INIT),--init=$(INIT)) \
		$(if $(filter command line,$(origin DATASET)),--dataset=$(DATASET)) --demonstrations=$(DEMOS) \
		--episodes=$(FT_EPISODES) --seed=$(SEED) --guide=$(GUIDE) --realtime_factor=$(REALTIME) --device=$(DEVICE) \
		--out=$(if $(filter command line,$(origin OUT)),$(OUT),outputs/$(SCENARIO)/$(METHOD)-s$(SEED)) \
		$(if $(filter 1 true yes,$(RESUME)),--resume=true) $(if $(filter 1 true yes,$(APPEND_TO_DEMOS)),--append_to_demos=true) \
		--perception=$(PERCEPTION) $(if $(PERCEPTION_MODEL),--perception_model=$(PERCEPTION_MODEL))

## The perception stage: drive the scenario for (frame, objects) pairs, fit the detector that
## gives the object-level policies their road users from the camera (docs/evaluation.md):
## make perception SCENARIO=left_turn OUT=outputs/left_turn/perception; then its metrics on
## held-out test frames: make perception-eval CHECKPOINT=outputs/left_turn/perception
perception: install
	$(PY) -m pipeline.perception --scenario=$(SCENARIO) --seed=$(SEED) \
		--out=$(if $(filter command line,$(origin OUT)),$(OUT),outputs/$(SCENARIO)/perception)
perception-eval: install
	$(PY) -m evaluation.perception_eval --checkpoint=$(CHECKPOINT)

## The paper's test protocol (no guidance, density 0.6-0.8, blind spot, disjoint seeds);
## PERCEPTION=learned gives an object-level policy its road users from PERCEPTION_MODEL (default:
## the checkpoint's perception/ folder) on the camera's frames instead of the simulator's list:
## make evaluate CHECKPOINT=outputs/overtake/tebc EPISODES=50 SEEDS=3 OUT=outputs/eval/overtake-pta-bc
## VIDEOS=n also films the first n failed and first n successful test episodes into OUT/videos/.
SEEDS ?= 3
BLIND_SPOT ?= road_users
VIDEOS ?= 0
## PROTOCOL=validation: the validation seeds, for experiments (the test seeds are for reported tables).
PROTOCOL ?= test
evaluate: install
	$(PY) -m evaluation.evaluate --checkpoint=$(CHECKPOINT) --episodes=$(EPISODES) --seeds=$(SEEDS) --blind_spot=$(BLIND_SPOT) --protocol=$(PROTOCOL) --videos=$(VIDEOS) --device=$(DEVICE) \
		--perception=$(PERCEPTION) $(if $(PERCEPTION_MODEL),--perception_model=$(PERCEPTION_MODEL)) \
		$(if $(filter command line,$(origin OUT)),--out=$(OUT))

## Watch a dataset's episodes: an MP4 and a PNG per episode (docs/videos.md); EPISODE empty: all.
## make visualize DATASET=datasets/overtake-demos EPISODE=3 OUT=outputs/videos/overtake-demos
EPISODE ?=
.PHONY: visualize perception perception-eval
visualize: install
	$(PY) -m evaluation.visualize --dataset=$(DATASET) $(if $(EPISODE),--episode=$(EPISODE)) \
		--out=$(if $(filter command line,$(origin OUT)),$(OUT),outputs/videos/$(notdir $(DATASET)))

## Share a dataset or a checkpoint on the Hugging Face Hub, or bring a dataset into datasets/:
## make push DATASET=datasets/overtake-demos REPO_ID=user/name   make push CHECKPOINT=outputs/overtake/tebc REPO_ID=user/name
## make pull REPO_ID=user/name DATASET=datasets/name
CHECKPOINT ?=
push: install
	$(PY) -m pipeline.hub --command=push --dataset=$(DATASET) --repo_id=$(REPO_ID) $(if $(CHECKPOINT),--checkpoint=$(CHECKPOINT))

pull: install
	$(PY) -m pipeline.hub --command=pull --dataset=$(DATASET) --repo_id=$(REPO_ID)

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

## tests/test_person.py drives the recorder in a real X server: on Debian, the X tools it needs
## are installed here when missing (as root, or with sudo -n); without apt the test skips.
X_TOOLS := xvfb xdotool x11-utils imagemagick
test: lint
	@if ! command -v Xvfb >/dev/null || ! command -v xdotool >/dev/null \
		|| ! command -v xwininfo >/dev/null || ! command -v import >/dev/null; then \
		if ! command -v apt-get >/dev/null; then echo "no apt-get: tests/test_person.py will skip"; \
		else SUDO=$$([ "$$(id -u)" = 0 ] || echo "sudo -n"); \
			$$SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq \
			&& $$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(X_TOOLS) \
			|| echo "could not install $(X_TOOLS): tests/test_person.py will skip"; fi; fi
	$(VENV)/bin/pytest

## The edit-and-test loop: ruff and the tests not marked slow (under 3 minutes on 2 cores).
test-fast: lint
	$(VENV)/bin/pytest -m "not slow"

bench: install
	$(PY) -m evaluation.bench

## The scenario table of docs/scenarios.md ("Drivers on both scenarios"): expert, zero and
## random drivers on both scenarios.
scenario-table: install
	$(PY) -m evaluation.scenario_table --episodes=$(EPISODES) --seed=$(SEED)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
