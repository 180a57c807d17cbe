"""Every command-line stage answers ``--help`` (draccus hands field docstrings to argparse)."""

import importlib

import draccus
import pytest

CONFIGS = [
    ("pipeline.record", "RecordConfig"),
    ("pipeline.pretrain", "PretrainConfig"),
    ("pipeline.finetune", "FinetuneConfig"),
    ("evaluation.study", "StudyConfig"),
    ("pipeline.hub", "HubConfig"),
    ("evaluation.evaluate", "EvaluateConfig"),
    ("evaluation.report", "ReportConfig"),
    ("evaluation.scenario_table", "TableConfig"),
    ("evaluation.bench", "BenchConfig"),
    ("evaluation.learner_bench", "LearnerBenchConfig"),
    ("evaluation.intervention_probe", "ProbeConfig"),
    ("evaluation.traffic_breakdown", "BreakdownConfig"),
    ("evaluation.perception_bound", "PerceptionBoundConfig"),
    ("evaluation.failure_overlap", "OverlapConfig"),
    ("evaluation.visualize", "VisualizeConfig"),
    ("scenarios.drive", "DriveConfig"),
]


@pytest.mark.parametrize(("module", "name"), CONFIGS)
def test_help_lists_every_option(module, name, capsys):
    config_class = getattr(importlib.import_module(module), name)
    with pytest.raises(SystemExit) as exit_:
        draccus.parse(config_class=config_class, args=["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert all(f"--{field}" in text for field in config_class.__dataclass_fields__)
