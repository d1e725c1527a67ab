"""The settings records (agents/settings.py, evaluation_settings.py): built from the YAML alone, no
Python defaults, frozen, and each range table naming fields of its own record."""

from __future__ import annotations

import dataclasses
import typing

import pytest
from omegaconf import OmegaConf

from po4ncpa_cli.agents.settings import (FittingDelaySettings, NetworkSettings, OpticalSettings,
                                         PhaseDiversitySettings, Po4ncpaSettings)
from po4ncpa_cli.config import ConfigError, compose
from po4ncpa_cli.config.compose import agent_config
from po4ncpa_cli.config.sections import TrainSpec
from po4ncpa_cli.evaluation_settings import EvalSettings, EvaluateSettings

def _field_paths(record) -> set[str]:
    """Dotted paths of a record's fields, nested records' included (``network.hidden``)."""
    hints = typing.get_type_hints(record)
    out = set()
    for f in dataclasses.fields(record):
        tp = hints[f.name]
        inner = [t for t in (tp, *typing.get_args(tp)) if dataclasses.is_dataclass(t)]
        out |= {f.name} | ({f"{f.name}.{p}" for p in _field_paths(inner[0])} if inner else set())
    return out


def _missing(record, node) -> list[str]:
    return [f.name for f in dataclasses.fields(record) if f.name not in node]


@pytest.mark.parametrize("agent", ["po4ncpa", "po4ncpa_optical", "po4ncpa_paper", "po4ncpa_svc", "po4ncpa_smoke"])
def test_every_field_of_the_agent_record_is_in_its_yaml(agent):
    """The YAML holds every key (defaults live there only): nothing comes from ``RECORDED_BEFORE``."""
    cfg = compose("train", [f"agent={agent}"])
    for record, node in [(Po4ncpaSettings, cfg.agent), (NetworkSettings, cfg.agent.network),
                         (OpticalSettings, cfg.agent.optical)]:
        assert _missing(record, node) == [], record.__name__
    settings = Po4ncpaSettings.from_config(cfg.agent, "agent")
    assert isinstance(settings.network.channels, tuple) and isinstance(settings.obs_scale, float)


def test_every_field_of_the_train_record_is_in_its_yaml_and_its_table_names_its_fields():
    cfg = compose("train", [])
    assert _missing(TrainSpec, cfg.train) == []
    train = TrainSpec.from_config(cfg.train, "train")
    assert train.episodes == cfg.train.episodes and train.budget_s is None
    assert set(TrainSpec.RANGES) <= _field_paths(TrainSpec)


@pytest.mark.parametrize("protocol", ["quick", "paper"])
def test_every_field_of_the_evaluation_records_is_in_its_yaml(protocol):
    cfg = compose("evaluate", ["run=x", f"eval={protocol}"])
    assert _missing(EvalSettings, cfg.eval) == [] and _missing(EvaluateSettings, cfg.evaluate) == []
    assert EvaluateSettings.from_config(cfg.evaluate, "evaluate").controllers[0] == "agent"
    assert EvalSettings.from_config(cfg.eval, "eval").static.discard == 3


@pytest.mark.parametrize("record, name", [(PhaseDiversitySettings, "phase_diversity"),
                                          (FittingDelaySettings, "fitting_delay")])
def test_every_field_of_an_untrained_controller_is_in_its_yaml(record, name):
    node = agent_config(name)
    assert _missing(record, node) == []
    record.from_config(node, "agent")


def test_a_missing_key_is_an_error_not_a_default():
    node = agent_config("phase_diversity")
    del node["window"]
    with pytest.raises(ConfigError, match=r"^agent\.window is missing$"):
        PhaseDiversitySettings.from_config(node, "agent")


def test_a_config_recorded_before_a_key_reads_as_that_run_did():
    """Keys added after runs were first recorded: absent, they take ``RECORDED_BEFORE`` (the
    paper's loss, additive conditioning, ...), not the YAML's default for a new run."""
    cfg = OmegaConf.to_container(compose("train", ["agent=po4ncpa"]).agent)
    for key in Po4ncpaSettings.RECORDED_BEFORE:
        cfg.pop(key)
    for key in NetworkSettings.RECORDED_BEFORE:
        cfg["network"].pop(key)
    old = Po4ncpaSettings.from_config(OmegaConf.create(cfg), "agent")
    assert (old.policy_objective, old.command_penalty, old.clip_gradient, old.dynamics, old.optical) == \
        ("squared", 0.0, "zero", "cnn", None)
    assert (old.network.conditioning, old.network.masked_output) == ("additive", False)
    new = Po4ncpaSettings.from_config(compose("train", ["agent=po4ncpa"]).agent, "agent")
    assert new.policy_objective == "norm" and new.network.masked_output is True


def test_records_are_frozen():
    settings = Po4ncpaSettings.from_config(compose("train").agent, "agent")
    with pytest.raises(dataclasses.FrozenInstanceError):
        settings.leak = 0.5


@pytest.mark.parametrize("record", [Po4ncpaSettings, OpticalSettings, PhaseDiversitySettings, EvalSettings,
                                    EvaluateSettings])
def test_each_range_row_names_a_field_of_its_record(record):
    assert set(record.RANGES) <= _field_paths(record), set(record.RANGES) - _field_paths(record)
