"""The study sweep on a local Ray (tiny real trials), its resumption, and the report it feeds."""

import json
from pathlib import Path

import pytest

from evaluation.report import ReportConfig, report
from evaluation.study import PROFILES, StudyConfig, plan, resolve, study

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
    probe = next(t for t in trials if t.name == "overtake/pta-rlhg-s0/probe")
    curve = json.loads((probe.folder / "curve.json").read_text())["results"]
    assert [r["run_episode"] for r in curve] == [0, 3], "the start, then the last snapshot"


def test_the_report_renders_table_ii_and_the_figures_from_a_real_run(tiny_study, tmp_path):
    config, _ = tiny_study
    path = report(ReportConfig(runs=config.root, out=str(tmp_path / "report")))
    text = path.read_text()
    metrics = json.loads(
        (next(t for t in plan(*resolve(config)) if t.name == "overtake/tebc/test").folder
         / "metrics.json").read_text()
    )  # fmt: skip
    row = next(line for line in text.splitlines() if line.startswith("| TEBC |"))
    collision = float(row.split("|")[2].split("±")[0])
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
    assert len([t for t in trials if t.resumable]) == 6 * 3 * 2
    for trial in trials:
        assert all(need in {t.name for t in trials} for need in trial.needs)


def test_report_without_runs_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no fine-tuning run"):
        report(ReportConfig(runs=str(tmp_path), out=str(tmp_path / "out")))


def test_a_profiles_training_traffic_reaches_recording_and_fine_tuning_only():
    from dataclasses import replace

    traffic = ("--rear_vacancy", "--density_low")
    _, root, datasets = resolve(StudyConfig(profile="quick"))
    fixed = replace(PROFILES["quick"], rear_vacancy=0.0, finetune_density_low=None)
    for trial in plan(fixed, root, datasets):
        assert not [a for a in trial.command if a.startswith(traffic)], trial.name
    expected = {
        ("overtake", "pipeline.record"): {"--rear_vacancy=0.3"},
        ("overtake", "pipeline.finetune"): {"--rear_vacancy=0.3", "--density_low=0.5"},
        ("left_turn", "pipeline.finetune"): {"--density_low=0.5"},  # an overtaking option
    }
    for trial in plan(PROFILES["quick"], root, datasets):
        options = {a for a in trial.command if a.startswith(traffic)}
        key = (trial.name.split("/")[0], trial.command[2])
        assert options == expected.get(key, set()), trial.name


def test_every_profile_shares_one_set_of_defaults_and_differs_only_in_budget():
    from dataclasses import asdict

    budget = {"bc_steps", "episodes", "seeds", "test_episodes", "test_seeds"}
    budget |= {"scenarios", "methods", "baselines", "probe_episodes"}
    budget |= {"record_workers", "extra_blind_spots", "bc_threads", "finetune_threads"}
    settings = {
        name: {k: v for k, v in asdict(profile).items() if k not in budget}
        for name, profile in PROFILES.items()
    }
    assert settings["quick"] == settings["paper"] == settings["demo"]
    profile, root, datasets = resolve(StudyConfig(profile="quick"))
    commands = {t.name: t.command for t in plan(profile, root, datasets)}
    for scenario in ("overtake", "left_turn"):
        assert "--policy=pooled" in commands[f"{scenario}/bc"]
        assert "--policy=objects" in commands[f"{scenario}/tebc"]
        for method in ("td3", "rlfd", "hug-rl", "pa-rlhg", "pta-rl", "pta-rlhg"):
            run = commands[f"{scenario}/{method}-s2"]
            assert "--observation=objects" in run
            on_left_turn = "--updates_per_step=0.1" in run
            assert on_left_turn == (scenario == "left_turn"), "every method on the left turn"
    assert f"--init={root / 'left_turn' / 'bc'}" in commands["left_turn/pa-rlhg-s0"]
    assert "--refit.every=20" in commands["left_turn/hug-rl-s1"], "three refits in 60 episodes"
    assert not [a for a in commands["overtake/hug-rl-s1"] if a.startswith("--refit")]
    assert "--checkpoint_every=20" in commands["left_turn/hug-rl-s1"], "a snapshot at each refit"
    assert not [a for a in commands["overtake/hug-rl-s1"] if a.startswith("--checkpoint_every")]
    tests = {t.name: t for t in plan(profile, root, datasets) if t.name.endswith("/test")}
    start_test = root / "left_turn" / "tebc" / "test"
    assert f"--same_as={start_test}" in tests["left_turn/pta-rl-s2/test"].command
    assert "left_turn/tebc/test" in tests["left_turn/pta-rl-s2/test"].needs
    assert (
        f"--same_as={root / 'overtake' / 'bc' / 'test'}"
        in tests["overtake/pa-rlhg-s0/test"].command
    )
    assert not [a for a in tests["left_turn/hug-rl-s0/test"].command if "same_as" in a]
    profile, root, datasets = resolve(StudyConfig(profile="quick", refits=0))
    assert not [a for t in plan(profile, root, datasets) for a in t.command if "refit.every" in a]
    with pytest.raises(ValueError, match="--refits"):
        resolve(StudyConfig(refits=-1))
    with pytest.raises(ValueError, match="--demos must be 1 or more, got 0"):
        resolve(StudyConfig(demos=0))
    probes = {
        t.name: t.command for t in plan(*resolve(StudyConfig(profile="quick"))) if "probe" in t.name
    }
    assert "--episodes=120" in probes["overtake/pta-rlhg-s0/probe"]
    assert "--episodes=20" in probes["left_turn/hug-rl-s2/probe"]
    fewer = {t.name: t.command for t in plan(*resolve(StudyConfig(probe_episodes=7)))}
    assert "--episodes=7" in fewer["left_turn/pa-rlhg-s1/probe"]
    assert not [n for n in plan(*resolve(StudyConfig(probe_episodes=0))) if "probe" in n.name]
    with pytest.raises(ValueError, match="--probe_episodes must be 0 or more, got -1"):
        resolve(StudyConfig(probe_episodes=-1))


def test_a_scenarios_guided_options_and_threads_reach_its_fine_tuning_runs_only():
    from dataclasses import replace

    flag = "--surrogate.label_every_step=true"
    _, root, datasets = resolve(StudyConfig(profile="quick"))
    recipe = replace(
        PROFILES["quick"],
        guided_options={"left_turn": (flag,)},
        finetune_threads={"left_turn": 2},
    )
    trials = plan(recipe, root, datasets)
    with_flag = {t.name for t in trials if flag in t.command}
    expected = {f"left_turn/{m}-s{s}" for m in ("pta-rlhg", "pa-rlhg", "hug-rl") for s in (0, 1, 2)}
    assert with_flag == expected
    two = {t.name for t in trials if t.cpus == 2 and t.resumable}
    assert two == {t.name for t in trials if t.name.startswith("left_turn/") and t.resumable}
    assert all("--threads=2" in t.command for t in trials if t.name in two)
    assert all("--threads=1" in t.command for t in trials if t.resumable and t.name not in two)
    records = [t for t in trials if t.name.endswith("/record")]
    assert records and all(t.cpus == 2 and "--workers=2" in t.command for t in records)
    cloned = [t for t in trials if "pipeline.pretrain" in t.command]
    assert cloned and all(t.cpus == 1 and "--threads=1" in t.command for t in cloned)
    two_threads = plan(replace(recipe, bc_threads=2), root, datasets)
    assert all(
        t.cpus == 2 and "--threads=2" in t.command
        for t in two_threads
        if "pipeline.pretrain" in t.command
    )


def test_the_demo_profile_runs_both_scenarios_on_the_object_level_actor():
    from dataclasses import replace

    both = ["overtake", "left_turn"]
    profile, root, datasets = resolve(StudyConfig(profile="demo", scenarios=both))
    commands = {t.name: t.command for t in plan(profile, root, datasets)}
    for scenario in both:
        assert "--policy=objects" in commands[f"{scenario}/tebc"]
        assert "--observation=objects" in commands[f"{scenario}/pta-rlhg-s0"]
    assert "--episodes=20" in commands["overtake/record"]
    assert "--episodes=100" in commands["left_turn/record"]
    assert (
        "overtake/pta-rlhg-s0/probe" in commands and "left_turn/pta-rlhg-s0/probe" not in commands
    )
    assert "--surrogate.danger_only=true" in commands["left_turn/pta-rlhg-s0"]
    assert "--surrogate.danger_only=true" not in commands["overtake/pta-rlhg-s0"]
    profile, root, datasets = resolve(StudyConfig(profile="demo", scenarios=both, demos=5))
    commands = {t.name: t.command for t in plan(profile, root, datasets)}
    assert all("--episodes=5" in commands[f"{s}/record"] for s in both)
    pixels = replace(PROFILES["quick"], object_scenarios=())
    commands = {t.name: t.command for t in plan(pixels, root, datasets)}
    assert "--policy=pta" in commands["overtake/tebc"] and "--policy=cnn" in commands["overtake/bc"]
    assert "--observation=frames" in commands["overtake/pta-rlhg-s0"]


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
    assert not summary["failed"] and len(summary["ran"]) == 2 * (1 + 2 + 6 + 8)
    table = json.loads((Path(summary["report"]).parent / "table_ii.json").read_text())
    rows = table["road_users"]
    assert set(rows) == {"td3", "rlfd", "hug-rl", "bc", "tebc", "pa-rlhg", "pta-rl", "pta-rlhg"}
    for method, row in rows.items():
        assert set(row) == {"overtake", "left_turn"}, method
    lines = summary["table"].splitlines()
    assert "left_turn Succ. (%)" in lines[0] and "overtake Succ. (%)" in lines[0]
    assert len(lines) == 2 + 8
