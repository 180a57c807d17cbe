"""``make reproduce``: the whole study as a sweep of trials on Ray, resumable.

    python -m evaluation.study --profile=quick        # local Ray, one trial per CPU
    RAY_ADDRESS=ray://head:10001 python -m evaluation.study --profile=paper   # a cluster

Trials, per scenario: record the demonstrations (the surrogate human, a scripted stand-in) ->
behaviour cloning of BC and TEBC -> fine-tuning of each RL method x seed (each run appends its
episodes to its own dataset; RLfD preloads the demonstrations) -> the test protocol on every
policy -> the report. Each trial is one stage's own command (``python -m pipeline...``) run in a
subprocess by a Ray task that holds one CPU. A stage takes its scenario's recipe
(``pipeline.recipes``) as its defaults, so the study passes it only paths, seeds and budgets:
``make pretrain`` and ``make finetune`` with the same paths train what the study trains. The
stage writes ``trial.json`` into its folder when it has finished, and a rerun skips every trial
that has one. An interrupted fine-tuning run continues from its last checkpoint
(``--resume=true``); an interrupted recording or behaviour cloning starts again from nothing
(they take seconds to minutes).

On a cluster every node needs the project installed at the same path and ``--root`` and
``--datasets`` on a filesystem they share.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import draccus

from evaluation.report import LEARNED, ReportConfig, report, row_of, table_markdown
from pipeline.cli import one_line_errors
from pipeline.perception import PERCEPTION_MODES
from pipeline.protocol import TEST_BLIND_SPOT
from pipeline.recipes import BASELINES, METHODS, RECIPES, recipe
from pipeline.writer import journal_dir
from scenarios.config import BLIND_SPOT_MODES


@dataclass(frozen=True)
class Profile:
    """A study's budget: what runs and how much. What each stage trains with is its scenario's
    recipe (``pipeline.recipes``), which the stages apply themselves."""

    episodes: int
    """Fine-tuning episodes per run."""
    seeds: tuple[int, ...]
    """Training seeds of every RL method."""
    test_episodes: int
    """Test episodes per evaluation seed."""
    test_seeds: int
    """Evaluation seeds per policy."""
    scenarios: tuple[str, ...] = ("overtake", "left_turn")
    methods: tuple[str, ...] = tuple(METHODS)
    """RL methods run, each on the scenarios whose recipe has it (``Recipe.offers``: the
    ``dagger`` reference row on the left turn only)."""
    baselines: tuple[str, ...] = tuple(BASELINES)
    """Behaviour-cloning baselines tested beside the RL methods."""
    record_workers: int = 2
    """Processes that drive the demonstrations at once (Ray reserves as many CPUs); the dataset
    is the same for any number."""
    extra_blind_spots: tuple[str, ...] = ()
    """Blind-spot modes tested besides the protocol's (``road_users``), e.g. ``none`` to tell the
    blind spot's effect from the lower traffic's; written to ``<run>/test-<mode>/``."""
    bc_threads: int = 1
    """Torch threads (and Ray CPUs) of each behaviour-cloning trial."""
    finetune_threads: dict[str, int] = field(default_factory=dict)
    """Per scenario, the torch threads (and Ray CPUs) of each fine-tuning run (default 1)."""
    probe_episodes: dict[str, int] = field(
        default_factory=lambda: {"overtake": 40, "left_turn": 40}
    )
    """Per scenario, the episodes of the intervention probe driven by each guided run's initial
    actor and snapshots, for Fig. 7's curve (a scenario left out, or 0 - no probe)."""
    demos: int | None = None
    """Demonstration episodes of every scenario (None - each recipe's)."""
    bc_steps: int | None = None
    """Behaviour-cloning steps (None - each recipe's)."""
    refits: int | None = None
    """Refits of each run whose recipe refits (the ``dagger`` row on the left turn; None - the
    recipe's; 0 - none)."""
    perception: str = "exact"
    """Where the object-level policies' road users come from in training (behaviour cloning,
    fine-tuning, the probe): exact (the simulator's list) or learned (the study's perception
    model on the camera's frames)."""
    camera_runs: bool = False
    """Also train the camera's path (``--perception=learned``): every behaviour-cloning
    baseline cloned on the detector's rows (``<bc>-camera``), every RL run fine-tuned from the
    camera (``<method>-camera-s<seed>``, from the profile's clone as its list-trained run), each
    tested from the camera: rows of their own beside the list-trained policies' tests from the
    camera."""
    tests: tuple[str, ...] = ("exact",)
    """The perceptions every policy is tested under (the protocol's blind spot): exact, and
    learned (the perception model, in ``<run>/test-learned/``). Learned in either brings the
    perception stage (``make perception``), whose model every policy checkpoint bundles."""

    def demonstrations(self, scenario: str) -> int:
        return recipe(scenario).demonstrations if self.demos is None else self.demos

    def probes(self, scenario: str) -> bool:
        return self.probe_episodes.get(scenario, 0) > 0

    @property
    def learns_perception(self) -> bool:
        return "learned" in (self.perception, *self.tests) or self.camera_runs

    @property
    def train_perceptions(self) -> tuple[str, ...]:
        """The perceptions the study trains under: the profile's, and learned with
        ``camera_runs`` (the camera's path)."""
        extra = ("learned",) if self.camera_runs and self.perception != "learned" else ()
        return (self.perception, *extra)


PROFILES = {
    "paper": Profile(episodes=500, seeds=(0, 1, 2), test_episodes=50, test_seeds=3),
    "quick": Profile(episodes=60, seeds=(0, 1, 2), test_episodes=50, test_seeds=3,
                     probe_episodes={"overtake": 120, "left_turn": 20}),
    "demo": Profile(episodes=150, seeds=(0,), test_episodes=50, test_seeds=3,
                    scenarios=("overtake",), methods=("pta-rlhg",), baselines=("tebc",),
                    probe_episodes={"overtake": 120, "left_turn": 20}, bc_threads=2,
                    finetune_threads={"left_turn": 2}, tests=("exact", "learned"),
                    camera_runs=True),
}  # fmt: skip
"""Three budgets over the same recipes. ``paper``: the paper's 500 episodes per run. ``quick``:
every method and seed on this 2-core machine. Both run every method of ``METHODS`` where its
scenario's recipe has it: the paper's on both scenarios, the ``dagger`` reference row (beyond
the paper) on the left turn only. ``demo``: the end-to-end pipeline on Overtake
(``make demo``; ``make demo SCENARIO=left_turn`` on the left turn), PTA-RLHG and TEBC only, one
fine-tuning seed, tested on the 150 episodes of three evaluation seeds, from the simulator's
object list and from the camera through the perception stage's model, and the camera's path
besides (``camera_runs``: TEBC cloned on the detector's rows, PTA-RLHG fine-tuned from the
camera)."""


@dataclass
class StudyConfig:
    profile: str = "quick"
    """paper, quick or demo (see PROFILES)."""
    root: str | None = None
    """Folder of the study's runs (default - outputs/study-<profile>)."""
    datasets: str | None = None
    """Folder of its datasets (default - datasets/study-<profile>)."""
    scenarios: list[str] | None = None
    """Only these scenarios (default - the profile's)."""
    methods: list[str] | None = None
    """Only these RL methods (default - the profile's); pretrained ones bring their BC stage."""
    baselines: list[str] | None = None
    """Only these behaviour-cloning baselines, of bc and tebc (default - the profile's)."""
    seeds: list[int] | None = None
    """Only these training seeds (default - the profile's)."""
    episodes: int | None = None
    """Fine-tuning episodes per run (default - the profile's)."""
    demos: int | None = None
    """Demonstration episodes of every scenario (default - each scenario's recipe)."""
    bc_steps: int | None = None
    """Behaviour-cloning steps (default - each scenario's recipe)."""
    test_episodes: int | None = None
    """Test episodes per evaluation seed (default - the profile's)."""
    test_seeds: int | None = None
    """Evaluation seeds (default - the profile's)."""
    probe_episodes: int | None = None
    """Intervention-probe episodes per snapshot of each guided run, in every scenario (default -
    the profile's, per scenario; 0 - none)."""
    refits: int | None = None
    """Refits of each run whose recipe refits (the ``dagger`` row on the left turn; default -
    the recipe's; 0 - none)."""
    extra_blind_spots: list[str] | None = None
    """Blind-spot modes tested besides the protocol's (default: the profile's; ``[]``: none)."""
    perception: str | None = None
    """exact or learned - the road users the policies train on (default - the profile's)."""
    tests: list[str] | None = None
    """The perceptions every policy is tested under, of exact and learned (default - the
    profile's)."""
    camera_runs: bool | None = None
    """Also train the camera's path, the baselines cloned on the detector's rows and every RL
    run fine-tuned from the camera (default - the profile's, true in demo)."""
    cpus: int | None = None
    """CPUs of the local Ray (default - all); ignored when RAY_ADDRESS names a cluster."""
    device: str = "auto"
    """Where each trial's networks run - auto (CUDA when available), cpu or cuda."""
    progress_every: float = 60.0
    """Seconds between the lines that show each running trial's progress."""
    report: bool = True
    """Write the report when every trial has finished."""
    report_dir: str | None = None
    """Folder of the report (default - reports/study-<profile>)."""


@dataclass
class Trial:
    name: str
    """Unique id, also the subfolder of the trial's log."""
    folder: Path
    """Where the stage writes; ``trial.json`` there marks it finished."""
    command: list[str]
    needs: list[str] = field(default_factory=list)
    resumable: bool = False
    """Fine-tuning - continue from the checkpoint instead of starting again."""
    clears: list[Path] = field(default_factory=list)
    """What a fresh (not resumed) run deletes first (default - ``folder``)."""
    cpus: int = 1
    """CPUs the stage uses (its torch threads); Ray reserves them, at most the cluster's."""

    @property
    def done(self) -> bool:
        return (self.folder / "trial.json").exists()


def resolve(config: StudyConfig) -> tuple[Profile, Path, Path]:
    if config.profile not in PROFILES:
        raise ValueError(f"unknown profile {config.profile!r}; choose one of {list(PROFILES)}")
    profile = PROFILES[config.profile]
    overrides = {
        "scenarios": config.scenarios,
        "methods": config.methods,
        "baselines": config.baselines,
        "seeds": config.seeds,
        "episodes": config.episodes,
        "bc_steps": config.bc_steps,
        "test_episodes": config.test_episodes,
        "test_seeds": config.test_seeds,
        "extra_blind_spots": config.extra_blind_spots,
        "demos": config.demos,
        "refits": config.refits,
        "perception": config.perception,
        "tests": config.tests,
        "camera_runs": config.camera_runs,
    }
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    profile = replace(profile, **{k: v for k, v in given.items() if v is not None})
    for name, least in (("probe_episodes", 0), ("demos", 1), ("refits", 0), ("bc_steps", 1)):
        value = getattr(config, name)
        if value is not None and value < least:
            raise ValueError(f"--{name} must be {least} or more, got {value}")
    if config.probe_episodes is not None:
        probes = {s: config.probe_episodes for s in profile.scenarios}
        profile = replace(profile, probe_episodes=probes)
    unknown = set(profile.scenarios) - set(RECIPES)
    if unknown:
        raise ValueError(f"unknown scenarios {sorted(unknown)}; choose from {list(RECIPES)}")
    unknown = set(profile.methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {list(METHODS)}")
    for method in config.methods or ():
        if not any(recipe(s).offers(method) for s in profile.scenarios):
            raise ValueError(
                f"{method} has no recipe on {', '.join(profile.scenarios)}; "
                f"it runs on {[s for s in RECIPES if recipe(s).offers(method)]}"
            )
    extra_modes = {"none", *BLIND_SPOT_MODES} - {TEST_BLIND_SPOT}
    unknown = set(profile.extra_blind_spots) - extra_modes
    if unknown:
        raise ValueError(
            f"unknown blind-spot modes {sorted(unknown)}; choose from {sorted(extra_modes)}"
        )
    unknown = {profile.perception, *profile.tests} - set(PERCEPTION_MODES)
    if unknown or not profile.tests:
        raise ValueError(
            f"--perception and --tests take {list(PERCEPTION_MODES)}, got "
            f"{profile.perception!r} and {list(profile.tests)}"
        )
    unknown = set(profile.baselines) - set(BASELINES)
    if unknown:
        raise ValueError(f"unknown baselines {sorted(unknown)}; choose from {list(BASELINES)}")
    root = Path(config.root or f"outputs/study-{config.profile}").resolve()
    datasets = Path(config.datasets or f"datasets/study-{config.profile}").resolve()
    return profile, root, datasets


PYTHON = [sys.executable, "-m"]


def plan(profile: Profile, root: Path, datasets: Path, device: str = "auto") -> list[Trial]:
    """Every trial of the study, each after the trials it needs."""
    trials: list[Trial] = []
    for scenario in profile.scenarios:
        demos = datasets / f"{scenario}-demos"
        record = _record_trial(profile, scenario, root, demos)
        trials.append(record)
        if profile.learns_perception:
            trials.append(_perception_trial(scenario, root, device))
        methods = [m for m in profile.methods if recipe(scenario).offers(m)]
        bc_needed = set(profile.baselines) | {
            METHODS[m].init for m in methods if METHODS[m].pretrained
        }
        for path, perception in enumerate(profile.train_perceptions):
            trials += _path_trials(
                profile, scenario, methods, sorted(bc_needed), perception, path == 0,
                root, datasets, demos, record.name, device,
            )  # fmt: skip
    return trials


def _path_trials(
    profile, scenario, methods, bc_needed, perception, main, root, datasets, demos, record_name,
    device,
) -> list[Trial]:  # fmt: skip
    """One scenario's clones, RL runs and tests trained under ``perception``: the profile's
    path (``main``: its clones are the RL runs' starts, it is tested under the profile's tests,
    its guided runs are probed) or the camera's (the baselines cloned on the detector's rows,
    RL fine-tuned from the camera from the profile's clones, tested from the camera)."""
    trials = [
        _bc_trial(profile, scenario, name, root, demos, record_name, device, perception)
        for name in (bc_needed if main else sorted(profile.baselines))
    ]
    tests = profile.tests if main else (perception,)
    tested = []
    for name in profile.baselines:
        row = row_of(name, perception)
        tested.append((f"{scenario}/{row}", root / scenario / row, None, tests))
    for method in methods:
        bc = METHODS[method].init  # a tested start: its trial name and folder
        tested_start = main and bc in profile.baselines
        start = (f"{scenario}/{bc}", root / scenario / bc) if tested_start else None
        for seed in profile.seeds:
            trial = _rl_trial(profile, scenario, method, seed, root, datasets, device, perception)
            trials.append(trial)
            tested.append((trial.name, trial.folder, start, tests))
            if main and METHODS[method].guidance and profile.probes(scenario):
                trials.append(_probe_trial(profile, scenario, trial, device))
    return trials + [
        trial
        for name, folder, start, tests in tested
        for trial in _test_trials(profile, name, folder, device, start, tests)
    ]


def _record_trial(profile: Profile, scenario: str, root: Path, demos: Path) -> Trial:
    command = PYTHON + [
        "pipeline.record",
        f"--scenario={scenario}",
        "--guide=surrogate",
        f"--episodes={profile.demonstrations(scenario)}",
        f"--dataset={demos}",
        "--seed=0",
        f"--workers={profile.record_workers}",
    ]
    # a partial recording would be appended to: start it over
    return Trial(
        f"{scenario}/record",
        root / scenario / "demos",
        command,
        clears=[demos, journal_dir(demos)],
        cpus=profile.record_workers,
    )


def _perception_trial(scenario: str, root: Path, device: str) -> Trial:
    """The perception stage: drive frames, fit the detector (``make perception``)."""
    folder = root / scenario / "perception"
    command = PYTHON + [
        "pipeline.perception",
        f"--scenario={scenario}",
        f"--out={folder}",
        "--seed=0",
        "--threads=2",
        f"--device={device}",
    ]
    # on the path to every clone (it bundles the model): both cores
    return Trial(f"{scenario}/perception", folder, command, cpus=2)


def _perception_args(
    profile: Profile, scenario: str, root: Path, perception: str | None = None
) -> tuple[list[str], list[str]]:
    """A training stage's perception options (``perception``, default the profile's) and the
    trial they need: the study's model is bundled into every checkpoint, and read where the
    stage trains on it."""
    if not profile.learns_perception:
        return [], []
    args = [f"--perception={perception or profile.perception}",
            f"--perception_model={root / scenario / 'perception'}"]  # fmt: skip
    return args, [f"{scenario}/perception"]


def _bc_trial(profile, scenario, name, root, demos, record_name, device, perception=None) -> Trial:
    """A behaviour-cloning baseline or start, on the rows of ``perception`` (default - the
    profile's): one cloned on the detector's rows is ``<name>-camera``."""
    perception = perception or profile.perception
    row = row_of(name, perception)
    folder = root / scenario / row
    command = PYTHON + [
        "pipeline.pretrain",
        f"--dataset={demos}",
        f"--policy={name}",
        f"--out={folder}",
        "--eval_episodes=0",
        "--seed=0",
        f"--threads={profile.bc_threads}",
        f"--device={device}",
    ]
    if profile.bc_steps is not None:
        command.append(f"--steps={profile.bc_steps}")
    args, needs = _perception_args(profile, scenario, root, perception)
    return Trial(
        f"{scenario}/{row}",
        folder,
        command + args,
        needs=[record_name, *needs],
        cpus=profile.bc_threads,
    )


def _rl_trial(profile, scenario, method, seed, root, datasets, device, perception=None) -> Trial:
    """A fine-tuning run, under ``perception`` (default - the profile's), from the profile's
    clone: one trained from the camera is the ``<method>-camera`` row (``report.row_of``). On
    the left turn PTA-RLHG fine-tuned from the camera from the list's clone drove 65.3%, from
    the clone of the detector's rows 46.0% (docs/experiments.md, 2026-12-24's second entry)."""
    perception = perception or profile.perception
    run = f"{row_of(method, perception)}-s{seed}"
    folder = root / scenario / run
    threads = profile.finetune_threads.get(scenario, 1)
    command = PYTHON + [
        "pipeline.finetune",
        f"--scenario={scenario}",
        f"--method={method}",
        f"--dataset={datasets / f'{scenario}-{run}'}",
        f"--demonstrations={datasets / f'{scenario}-demos'}",
        f"--episodes={profile.episodes}",
        f"--seed={seed}",
        f"--out={folder}",
        f"--threads={threads}",
        f"--device={device}",
    ]
    guidance = recipe(scenario).guidance(method)
    if guidance is not None and guidance.refits and profile.refits is not None:
        command.append(f"--refit.rounds={profile.refits}")
    args, perception_needs = _perception_args(profile, scenario, root, perception)
    command += args
    needs = [f"{scenario}/record", *perception_needs]
    if METHODS[method].init is not None:  # the profile's clone, whatever the run's perception
        start = row_of(METHODS[method].init, profile.perception)
        command.append(f"--init={root / scenario / start}")
        needs.append(f"{scenario}/{start}")
    name = f"{scenario}/{run}"
    return Trial(name, folder, command, needs, resumable=True, cpus=threads)


def _probe_trial(profile: Profile, scenario: str, run: Trial, device: str) -> Trial:
    """The intervention probe over a guided run: its start and each snapshot, fixed episodes."""
    folder = run.folder / "probe"
    command = PYTHON + [
        "evaluation.intervention_probe",
        f"--run={run.folder}",
        f"--episodes={profile.probe_episodes[scenario]}",
        f"--out={folder / 'curve.json'}",
        "--threads=1",
        f"--device={device}",
    ]
    return Trial(f"{run.name}/probe", folder, command, needs=[run.name])


def _test_trials(
    profile: Profile,
    name: str,
    folder: Path,
    device: str,
    start: tuple[str, Path] | None = None,
    perceptions: tuple[str, ...] | None = None,
) -> list[Trial]:
    """The tests of the policy in ``folder`` under each of ``perceptions`` (default - the
    profile's tests; learned with the model bundled in its checkpoint); a run pretrained from a
    tested baseline (``start``: its trial name and folder) reuses its start's test where its
    actor never moved (``evaluate --same_as``)."""
    perceptions = profile.tests if perceptions is None else perceptions
    modes = [("test" if p == "exact" else f"test-{p}", TEST_BLIND_SPOT, p) for p in perceptions]
    modes += [(f"test-{m}", m, "exact") for m in profile.extra_blind_spots]
    trials = []
    for subfolder, mode, perception in modes:
        command = PYTHON + [
            "evaluation.evaluate",
            f"--checkpoint={folder}",
            f"--episodes={profile.test_episodes}",
            f"--seeds={profile.test_seeds}",
            f"--blind_spot={mode}",
            f"--perception={perception}",
            f"--out={folder / subfolder}",
            f"--device={device}",
        ]
        needs = [name]
        if start is not None:
            start_name, start_folder = start
            command.append(f"--same_as={start_folder / subfolder}")
            needs.append(f"{start_name}/{subfolder}")
        trials.append(Trial(f"{name}/{subfolder}", folder / subfolder, command, needs=needs))
    return trials


def trial_progress(trial: Trial) -> str:
    """A running trial's progress: episodes done of the run and success so far (fine-tuning),
    or that it runs (the other stages write their results at the end)."""
    rows = trial.folder / "episodes.csv"
    total = next((a.split("=", 1)[1] for a in trial.command if a.startswith("--episodes=")), "?")
    if "pipeline.finetune" not in trial.command or not rows.exists():
        return "running"
    with rows.open(newline="") as f:
        success = [r["success"] == "True" for r in csv.DictReader(f)]
    rate = f", success so far {sum(success) / len(success):.0%}" if success else ""
    return f"episode {len(success)}/{total}{rate}"


def _print_running(trials: dict[str, Trial], log_root: Path, ended: set[str], since: float) -> None:
    """One line per trial this study started (its log is newer than ``since``) and not ended."""
    logs = {name: log_root / f"{name}.log" for name in trials}
    running = [
        t
        for name, t in trials.items()
        if name not in ended and logs[name].exists() and logs[name].stat().st_mtime >= since
    ]
    for trial in running:
        print(f"  running {trial.name}: {trial_progress(trial)}", flush=True)


def run_trial(trial: Trial, log_root: Path) -> dict:
    """Run one stage to completion in a subprocess; raise if it fails."""
    if trial.done:
        return json.loads((trial.folder / "trial.json").read_text())
    command = list(trial.command)
    if trial.resumable and (trial.folder / "pretrained_model").exists():
        command.append("--resume=true")
    else:
        for path in trial.clears or [trial.folder]:
            shutil.rmtree(path, ignore_errors=True)
    log = log_root / f"{trial.name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(trial.cpus)}
    env.setdefault("XDG_RUNTIME_DIR", "/tmp")
    start = time.time()
    with log.open("a") as f:
        f.write(f"$ {' '.join(command)}\n")
        f.flush()
        code = subprocess.call(command, stdout=f, stderr=subprocess.STDOUT, env=env)
    if code != 0:
        raise RuntimeError(f"trial {trial.name} failed with exit code {code}; see {log}")
    result = {"trial": trial.name, "command": command, "seconds": time.time() - start}
    trial.folder.mkdir(parents=True, exist_ok=True)
    _write_atomically(trial.folder / "trial.json", result)
    return result


def _write_atomically(path: Path, content: dict) -> None:
    """Write JSON through a staging file, so an interrupted write leaves the old file whole."""
    staging = path.with_name(path.name + ".tmp")
    staging.write_text(json.dumps(content, indent=2) + "\n")
    staging.rename(path)


def study(config: StudyConfig) -> dict:
    import ray

    began = time.time()
    profile, root, datasets = resolve(config)
    trials = plan(profile, root, datasets, config.device)
    root.mkdir(parents=True, exist_ok=True)
    record = root / "study.json"
    sittings = json.loads(record.read_text()).get("sittings", []) if record.exists() else []
    header = {"profile": config.profile, "settings": asdict(profile)}
    _write_atomically(record, {**header, "sittings": sittings})
    address = os.environ.get("RAY_ADDRESS")
    ray.init(
        address=address or None,
        num_cpus=None if address else (config.cpus or os.cpu_count()),
        include_dashboard=False,
        log_to_driver=False,
        ignore_reinit_error=True,
    )
    remote = ray.remote(num_cpus=1, max_retries=0)(_remote_trial)
    cluster_cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    refs: dict[str, object] = {}
    skipped = [t.name for t in trials if t.done]
    for trial in trials:
        if trial.done:
            continue
        needs = [refs[n] for n in trial.needs if n in refs]
        cpus = min(trial.cpus, cluster_cpus)
        refs[trial.name] = remote.options(num_cpus=cpus).remote(trial, root / "logs", *needs)
    pending = list(refs.values())
    names = {id(ref): name for name, ref in refs.items()}
    finished, failed = [], []
    print(
        f"study {config.profile}: {len(trials)} trials, {len(skipped)} finished before, "
        f"{len(pending)} to run on Ray ({ray.cluster_resources().get('CPU', 0):.0f} CPUs)",
        flush=True,
    )
    by_name, started = {t.name: t for t in trials}, time.time()
    while pending:
        ready, pending = ray.wait(pending, num_returns=1, timeout=config.progress_every)
        if not ready:
            _print_running(by_name, root / "logs", set(finished) | set(failed), started)
            continue
        name = names[id(ready[0])]
        try:
            ray.get(ready[0])
            finished.append(name)
            print(f"[{len(finished) + len(failed)}/{len(refs)}] done {name}", flush=True)
        except Exception as error:  # noqa: BLE001 -- report every failed trial, then stop
            failed.append(name)
            print(f"[{len(finished) + len(failed)}/{len(refs)}] FAILED {name}: {error}", flush=True)
    ray.shutdown()
    sittings.append({"started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(began)),
                     "seconds": round(time.time() - began, 1), "ran": len(finished),
                     "failed": len(failed), "skipped": len(skipped)})  # fmt: skip
    _write_atomically(record, {**header, "sittings": sittings})
    summary = {"root": str(root), "skipped": skipped, "ran": finished, "failed": failed}
    if failed:
        raise RuntimeError(
            f"{len(failed)} trial(s) failed: {failed}; logs in {root / 'logs'}; rerun to retry "
            "them (finished trials are kept)"
        )
    if config.report:
        path = report(
            ReportConfig(
                runs=str(root),
                out=config.report_dir or str(Path("reports") / f"study-{config.profile}"),
                title=f"PTA-RLHG study, profile {config.profile}",
                profile=config.profile,
            )
        )
        tables = json.loads((path.parent / "table_ii.json").read_text())
        summary["table"] = table_markdown(tables.get(TEST_BLIND_SPOT, {}))
        learned = tables.get(f"{TEST_BLIND_SPOT}, {LEARNED}")
        if learned:
            summary["learned_table"] = table_markdown(learned)
        summary["report"] = str(path)
    return summary


def _remote_trial(trial: Trial, log_root: Path, *needs) -> dict:
    return run_trial(trial, log_root)


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=StudyConfig)
    summary = study(config)
    if "table" in summary:
        print(summary["table"])
    if "learned_table" in summary:
        print(f"From the camera (learned perception):\n{summary['learned_table']}")
    print(
        f"study {config.profile}: ran {len(summary['ran'])}, skipped {len(summary['skipped'])} "
        f"already finished; runs in {summary['root']}"
        + (f"; report {summary['report']}" if "report" in summary else "")
    )


if __name__ == "__main__":
    main()
