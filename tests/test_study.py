"""The study sweep on a local Ray (tiny real trials), its resumption, and the report it feeds."""

import json
import shlex
import subprocess
from dataclasses import asdict
from pathlib import Path

import draccus
import pytest

from evaluation.report import ReportConfig, report
from evaluation.study import PROFILES, StudyConfig, Trial, plan, resolve, study
from pipeline.cli import parse_with_defaults
from pipeline.recipes import METHODS, finetune_defaults, record_defaults

TINY = dict(
    profile="quick",
    scenarios=["overtake"],
    methods=["pta-rlhg"],
    baselines=["tebc"],
    seeds=[0],
    episodes=3,
    demos=2,
    bc_steps=20,
    test_episodes=2,
    test_seeds=1,
    probe_episodes=2,
    extra_blind_spots=["none"],
    cpus=2,
    report=False,
)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    base = tmp_path_factory.mktemp("study")
    config = StudyConfig(root=str(base / "runs"), datasets=str(base / "data"), **TINY)
    first = study(config)
    return config, first


@pytest.mark.slow
def test_the_sweep_runs_its_trials_on_ray_and_skips_them_when_rerun(tiny_study):
    config, first = tiny_study
    names = {"overtake/record", "overtake/tebc", "overtake/pta-rlhg-s0"}
    names |= {"overtake/tebc/test", "overtake/pta-rlhg-s0/test"}
    names |= {"overtake/tebc/test-none", "overtake/pta-rlhg-s0/test-none"}
    names |= {"overtake/pta-rlhg-s0/probe"}
    assert set(first["ran"]) == names and not first["failed"]
    trials = plan(*resolve(config))
    marks = {t.name: (t.folder / "trial.json").stat().st_mtime_ns for t in trials}
    second = study(config)
    assert second["ran"] == [] and set(second["skipped"]) == names
    assert {t.name: (t.folder / "trial.json").stat().st_mtime_ns for t in trials} == marks
    # an interrupted trial (no trial.json) runs again; the ones before it do not
    test = next(t for t in trials if t.name == "overtake/pta-rlhg-s0/test")
    (test.folder / "trial.json").unlink()
    third = study(config)
    assert third["ran"] == [test.name]
    sittings = json.loads((Path(config.root) / "study.json").read_text())["sittings"]
    assert [(s["ran"], s["skipped"]) for s in sittings] == [(8, 0), (0, 8), (1, 7)]
    # 3 episodes are inside the critic warm-up: the actor has not moved, so its start's episodes
    start = next(t for t in trials if t.name == "overtake/tebc/test").folder
    reused = json.loads((test.folder / "metrics.json").read_text())
    assert reused["same_as"] == str(start)
    assert (test.folder / "episodes.csv").read_bytes() == (start / "episodes.csv").read_bytes()
    run = json.loads((trials[2].folder / "run.json").read_text())
    assert run["episodes"] == 3 and run["surrogate"]
    # the run and its start were trained with overtaking's recipe, which the study never names
    used = json.loads((trials[2].folder / "config.json").read_text())
    assert (used["observation"], used["rear_vacancy"], used["density_low"]) == ("objects", 0.3, 0.5)
    actor = json.loads((trials[1].folder / "pretrained_model" / "config.json").read_text())
    assert actor["kind"] == "objects"
    probe = next(t for t in trials if t.name == "overtake/pta-rlhg-s0/probe")
    curve = json.loads((probe.folder / "curve.json").read_text())["results"]
    assert [r["run_episode"] for r in curve] == [0, 3], "the start, then the last snapshot"


@pytest.mark.slow
def test_the_report_renders_table_ii_and_the_figures_from_a_real_run(tiny_study, tmp_path):
    config, _ = tiny_study
    path = report(ReportConfig(runs=config.root, out=str(tmp_path / "report")))
    text = path.read_text()
    metrics = json.loads(
        (next(t for t in plan(*resolve(config)) if t.name == "overtake/tebc/test").folder
         / "metrics.json").read_text()
    )  # fmt: skip
    row = next(line for line in text.splitlines() if line.startswith("| TEBC |"))
    collision = float(row.split("|")[2].split()[0])
    assert collision == pytest.approx(100 * metrics["pooled"]["collision_rate"], abs=0.05)
    assert "| PTA-RLHG | overtake | 0 | 3 | surrogate human (a scripted stand-in" in text
    assert "profile: **quick**" in text
    assert "| overtake | pretrained guided above its BC start | " in text, "the ordering check"
    assert "| PTA-RLHG | overtake | 0 | 2 | " in text, "each policy's test"
    tebc = next(t for t in plan(*resolve(config)) if t.name == "overtake/tebc").folder
    explained = json.loads((tebc / "eval.json").read_text())["validation_explained_variance"]
    rows = {
        line.split(" | ")[0]: line for line in text.splitlines() if " | overtake | 0 | 2 |" in line
    }
    assert rows["| TEBC"].endswith(f"| {'-' if explained is None else f'{explained:.3f}'} |")
    assert rows["| PTA-RLHG"].endswith("| - |"), "no held-out fit for a fine-tuned policy"
    sittings = json.loads((Path(config.root) / "study.json").read_text())["sittings"]
    assert text.count("- sitting started ") == len(sittings), "one line per sitting"
    assert "| fine-tuning | overtake | 1 | " in text
    protocol, stress = text.index("### Blind spot: road_users"), text.index("### Blind spot: none")
    assert protocol < stress, "the protocol's table comes first"
    figures = ("training-return", "training-distance", "final-episodes", "interventions")
    for name in (*figures, "interventions-probe"):
        figure = tmp_path / "report" / f"overtake-{name}.png"
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"({figure.name})" in text
    assert (tmp_path / "report" / "overtake-smoothness.png").exists()


def test_profiles_and_overrides_are_checked():
    assert PROFILES["paper"].episodes == 500 and PROFILES["paper"].seeds == (0, 1, 2)
    with pytest.raises(ValueError, match="unknown profile"):
        resolve(StudyConfig(profile="huge"))
    with pytest.raises(ValueError, match="unknown methods"):
        resolve(StudyConfig(methods=["sac"]))
    profile, root, datasets = resolve(StudyConfig(profile="paper"))
    trials = plan(profile, root, datasets)
    # the paper's six methods on both scenarios, the dagger row on the left turn, three seeds
    assert len([t for t in trials if t.resumable]) == (6 * 2 + 1) * 3
    for trial in trials:
        assert all(need in {t.name for t in trials} for need in trial.needs)


def test_report_without_runs_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no fine-tuning run"):
        report(ReportConfig(runs=str(tmp_path), out=str(tmp_path / "out")))


def stage_config(trial):
    """The config the trial's stage runs with: its command parsed as the stage's ``main``
    parses it (the scenario's recipe as defaults, the command line over them)."""
    from pipeline.finetune import FinetuneConfig
    from pipeline.pretrain import PretrainConfig, resolved
    from pipeline.record import RecordConfig

    args = trial.command[3:]
    if trial.command[2] == "pipeline.finetune":
        return parse_with_defaults(FinetuneConfig, finetune_defaults, args)
    if trial.command[2] == "pipeline.record":
        return parse_with_defaults(RecordConfig, record_defaults, args)
    config = draccus.parse(PretrainConfig, args=args)
    return resolved(config, trial.name.split("/")[0])


IGNORED = {"dataset", "demonstrations", "init", "out", "seed", "episodes", "threads", "device",
           "perception_model"}  # fmt: skip
"""What a run's options may differ in from the study's: paths, seeds, budgets, resources."""


def recipe_of(config) -> dict:
    return {k: v for k, v in asdict(config).items() if k not in IGNORED}


STUDY_OPTIONS = {
    "pipeline.record": {"scenario", "guide", "episodes", "dataset", "seed", "workers"},
    "pipeline.pretrain": {"dataset", "policy", "out", "eval_episodes", "seed", "threads", "device",
                          "perception", "perception_model"},
    "pipeline.finetune": {"scenario", "method", "dataset", "demonstrations", "episodes", "seed",
                          "out", "threads", "device", "init", "perception", "perception_model"},
}  # fmt: skip
"""The options the study may pass each stage: what to run, paths, seeds, budgets, resources, and
the perception the policies read (the study's model)."""


def test_the_study_passes_the_stages_only_paths_seeds_and_budgets():
    for name in PROFILES:
        for trial in plan(*resolve(StudyConfig(profile=name))):
            if trial.command[2] in STUDY_OPTIONS:
                given = {a[2:].split("=", 1)[0] for a in trial.command[3:]}
                assert given <= STUDY_OPTIONS[trial.command[2]], (name, trial.name)


def test_every_stage_runs_its_scenarios_recipe():
    _, root, _ = resolve(StudyConfig(profile="quick"))
    trials = {t.name: t for t in plan(*resolve(StudyConfig(profile="quick")))}
    for scenario in ("overtake", "left_turn"):
        record = stage_config(trials[f"{scenario}/record"])
        assert record.episodes == (20 if scenario == "overtake" else 100)
        assert record.rear_vacancy == (0.3 if scenario == "overtake" else 0.0)
        assert stage_config(trials[f"{scenario}/tebc"]).policy == "objects"
        assert stage_config(trials[f"{scenario}/bc"]).policy == "pooled"
        for method, spec in METHODS.items():
            name = f"{scenario}/{method}-s0"
            if spec.labeller and scenario == "overtake":
                assert name not in trials, "no dagger row on overtaking"
                continue
            config = stage_config(trials[name])
            assert config.observation == "objects" and config.density_low == 0.5
            assert config.rear_vacancy == record.rear_vacancy
            assert config.updates_per_step == (0.1 if spec.labeller else 1.0)
            assert config.surrogate.label_every_step == spec.labeller, (scenario, method)
            assert config.surrogate.danger_only == spec.labeller, (scenario, method)
            offsets = [-3.0, -1.5, 1.5, 3.0] if spec.labeller else []
            assert config.surrogate.speed_offsets == offsets, (scenario, method)
            assert config.refit.rounds == (3 if spec.labeller else 0), (scenario, method)
            start = None if spec.init is None else str(root / scenario / spec.init)
            assert config.init == start
        assert stage_config(trials[f"{scenario}/record"]).surrogate.speed_offsets == []
    fewer = {t.name: t for t in plan(*resolve(StudyConfig(refits=1, demos=5, bc_steps=7)))}
    assert stage_config(fewer["left_turn/dagger-s0"]).refit.rounds == 1
    assert stage_config(fewer["left_turn/pta-rlhg-s0"]).refit.rounds == 0
    assert stage_config(fewer["overtake/pta-rlhg-s0"]).refit.rounds == 0
    assert "--refit.rounds=1" not in fewer["left_turn/pta-rlhg-s0"].command
    assert stage_config(fewer["left_turn/record"]).episodes == 5
    assert stage_config(fewer["left_turn/bc"]).steps == 7
    with pytest.raises(ValueError, match="--refits must be 0 or more, got -1"):
        resolve(StudyConfig(refits=-1))
    with pytest.raises(ValueError, match="--demos must be 1 or more, got 0"):
        resolve(StudyConfig(demos=0))


def make_command(*assignments: str) -> list[str]:
    """The stage command ``make`` runs for a target and its variables (``make -n``)."""
    out = subprocess.run(
        ["make", "-n", "--no-print-directory", *assignments],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).parents[1],
    ).stdout
    command = out.replace("\\\n", " ").strip().splitlines()[-1]
    return ["python", "-m", *shlex.split(command.split(" -m ", 1)[1])]


def test_make_pretrain_and_finetune_with_no_options_train_what_the_study_trains(tmp_path):
    demo = resolve(StudyConfig(profile="demo", scenarios=["left_turn"]))
    trials = {t.name: t for t in plan(*demo)}
    demos = str(tmp_path / "demos")
    finetune = make_command(
        "finetune", "SCENARIO=left_turn", "METHOD=pta-rlhg", "INIT=a", f"DEMOS={demos}",
        "EPISODES=2",
    )  # fmt: skip
    run = Trial("left_turn/pta-rlhg-s0", tmp_path, finetune)
    assert recipe_of(stage_config(run)) == recipe_of(stage_config(trials[run.name]))
    quick = {t.name: t for t in plan(*resolve(StudyConfig(profile="quick")))}
    dagger = make_command(
        "finetune", "SCENARIO=left_turn", "METHOD=dagger", "INIT=a", f"DEMOS={demos}",
        "EPISODES=2",
    )  # fmt: skip
    run = Trial("left_turn/dagger-s0", tmp_path, dagger)
    assert recipe_of(stage_config(run)) == recipe_of(stage_config(quick[run.name]))
    assert stage_config(run).refit.rounds == 3, "the dagger row's recipe, through the same path"
    pretrain = make_command("pretrain", f"DATASET={demos}", f"OUT={tmp_path / 'tebc'}")
    bc = stage_config(Trial("left_turn/tebc", tmp_path, pretrain))
    study_bc = stage_config(trials["left_turn/tebc"])
    assert (bc.policy, bc.steps) == (study_bc.policy, study_bc.steps) == ("objects", 4000)
    record = make_command("record", "SCENARIO=left_turn", f"DATASET={demos}")
    assert stage_config(Trial("left_turn/record", tmp_path, record)).episodes == 100


def test_threads_and_cpus_of_each_trial_follow_the_profile():
    from dataclasses import replace

    _, root, datasets = resolve(StudyConfig(profile="quick"))
    threads = replace(PROFILES["quick"], finetune_threads={"left_turn": 2})
    trials = {t.name: t for t in plan(threads, root, datasets)}
    runs = [t for t in trials.values() if t.resumable]
    assert all(t.cpus == (2 if t.name.startswith("left_turn/") else 1) for t in runs)
    for name, cpus in (("left_turn/td3-s1", 2), ("overtake/td3-s1", 1), ("left_turn/tebc", 1)):
        assert trials[name].cpus == stage_config(trials[name]).threads == cpus, name
    record = trials["left_turn/record"]
    assert record.cpus == stage_config(record).workers == 2
    assert "left_turn/tebc/test" in trials["left_turn/pta-rl-s2/test"].needs
    assert "left_turn/tebc/test" not in trials["left_turn/hug-rl-s0/test"].needs
    probes = {t.name for t in plan(*resolve(StudyConfig(probe_episodes=0))) if "probe" in t.name}
    assert not probes
    with pytest.raises(ValueError, match="--probe_episodes must be 0 or more, got -1"):
        resolve(StudyConfig(probe_episodes=-1))


def test_the_demo_profile_runs_overtaking_and_one_seed():
    profile, _, _ = resolve(StudyConfig(profile="demo"))
    assert profile.scenarios == ("overtake",) and profile.seeds == (0,)
    assert profile.methods == ("pta-rlhg",) and profile.baselines == ("tebc",)


@pytest.mark.slow
def test_a_tiny_profiles_report_holds_every_method_and_both_scenarios(tmp_path):
    every_method = dict(scenarios=None, methods=None, baselines=None)  # the profile's: all
    cheaper = dict(episodes=2, bc_steps=10, test_episodes=1, probe_episodes=0, refits=0)
    config = StudyConfig(
        **{**TINY, **every_method, **cheaper, "extra_blind_spots": [], "report": True},
        root=str(tmp_path / "runs"),
        datasets=str(tmp_path / "data"),
        report_dir=str(tmp_path / "report"),
    )
    summary = study(config)
    # per scenario: record, bc, tebc, six runs and eight tests; the dagger row's run and test
    assert not summary["failed"] and len(summary["ran"]) == 2 * (1 + 2 + 6 + 8) + 2
    table = json.loads((Path(summary["report"]).parent / "table_ii.json").read_text())
    rows = table["road_users"]
    assert set(rows) == {"td3", "rlfd", "hug-rl", "bc", "tebc", "pa-rlhg", "pta-rl", "pta-rlhg",
                         "dagger"}  # fmt: skip
    for method, row in rows.items():
        scenarios = {"left_turn"} if method == "dagger" else {"overtake", "left_turn"}
        assert set(row) == scenarios, method
    lines = summary["table"].splitlines()
    assert "left_turn Succ. (%)" in lines[0] and "overtake Succ. (%)" in lines[0]
    assert len(lines) == 2 + 9 and lines[-1].startswith("| DAgger (scripted labeller) |")
