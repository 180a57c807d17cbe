"""Every command-line stage answers ``--help`` with its options and their docstrings."""

import importlib
import sys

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
    ("evaluation.perception_bound", "PerceptionBoundConfig"),
    ("pipeline.perception", "PerceptionStageConfig"),
    ("evaluation.perception_eval", "PerceptionEvalConfig"),
    ("lab.learnability", "LearnabilityConfig"),
    ("evaluation.visualize", "VisualizeConfig"),
    ("scenarios.drive", "DriveConfig"),
]


@pytest.mark.parametrize(("module", "name"), CONFIGS)
def test_the_stages_entry_point_answers_help_with_its_configs_options(module, name, capsys):
    """``main`` (as ``python -m <module> --help`` runs it) parses this config: its help shows
    the first field's option and the start of its docstring."""
    from draccus.wrappers.docstring import get_attribute_docstring

    stage = importlib.import_module(module)
    config_class = getattr(stage, name)
    first = next(iter(config_class.__dataclass_fields__))
    words = get_attribute_docstring(config_class, first).docstring_below.split()[:3]
    argv = sys.argv
    sys.argv = [module, "--help"]
    try:
        with pytest.raises(SystemExit) as exit_:
            stage.main()
    finally:
        sys.argv = argv
    assert exit_.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert f"--{first}" in text and " ".join(words) in text, (first, words)


@pytest.mark.parametrize(("module", "name"), CONFIGS)
def test_help_documents_every_option(module, name):
    """draccus takes a docstring whose first line holds one colon for a field definition and
    drops it; every option's help must survive that."""
    import typing

    from draccus.wrappers.docstring import get_attribute_docstring

    config_class = getattr(importlib.import_module(module), name)
    missing = []
    stack = [(config_class, "")]
    while stack:
        cls, prefix = stack.pop()
        hints = typing.get_type_hints(cls)
        for field_name in cls.__dataclass_fields__:
            if not get_attribute_docstring(cls, field_name).docstring_below:
                missing.append(prefix + field_name)
            kind = hints[field_name]
            if isinstance(kind, type) and hasattr(kind, "__dataclass_fields__"):
                stack.append((kind, f"{prefix}{field_name}."))
    assert not missing, f"--help shows no text for {missing}"
