"""`camrl_jax.config`: the evaluation protocol's defaults and refusals, and how two configs
are compared (checkpoint resumes, `make compare`'s run reuse, `make figures`' seed groups)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from camrl_jax.config import CAMRLConfig, ConfigError, TrainConfig, validate
from camrl_jax.config_diff import ABSENT, config_differences
from camrl_jax.run_log import to_jsonable


def test_the_evaluation_protocol_of_spec_section_12():
    cfg = TrainConfig()
    assert (cfg.eval_every, cfg.eval_episodes, cfg.final_eval_episodes) == (10, 10, 50)
    for field in ("eval_episodes", "final_eval_episodes"):
        for bad in (0, -1, 2.5):
            with pytest.raises(ConfigError, match=f"invalid {field}={bad!r}; it must be a pos"):
                validate(cfg.replace(**{field: bad}))


def test_config_differences_compare_as_config_json_stores_them():
    cfg = TrainConfig(camrl=CAMRLConfig(a=math.inf))
    stored = json.loads(json.dumps(to_jsonable(dataclasses.asdict(cfg))))  # inf -> null
    assert stored["camrl"]["a"] is None
    assert config_differences(stored, cfg) == []
    other = cfg.replace(epochs=3, final_eval_episodes=7)
    assert config_differences(cfg, other) == [
        ("epochs", 150, 3),
        ("final_eval_episodes", 50, 7),
    ]
    assert config_differences(cfg, other, ignore=("epochs",)) == [("final_eval_episodes", 50, 7)]
    assert config_differences({"a": 1}, {"a": 1.0}) == []  # numbers compare by value
    assert config_differences({"a": 1}, {"a": True}) == [("a", 1, True)]
    older = {k: v for k, v in stored.items() if k != "final_eval_episodes"}  # an older run
    assert config_differences(older, cfg) == [("final_eval_episodes", ABSENT, 50)]


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"init": "random"}, "unknown init 'random'; valid choices: shared, independent"),
        (
            {"camrl": CAMRLConfig(transfer_space="actions")},
            "unknown camrl.transfer_space 'actions'; valid choices: weights, policy",
        ),
        (
            {"camrl": CAMRLConfig(transfer_ratio=-0.1)},
            "invalid camrl.transfer_ratio=-0.1; it must be a finite number >= 0",
        ),
        (
            {"camrl": CAMRLConfig(fw_step="line")},
            "unknown camrl.fw_step 'line'; valid choices: classic, warm",
        ),
        (
            {"camrl": CAMRLConfig(transfer_ratio=0.1, omega_through_adam=True)},
            "invalid camrl.transfer_ratio=0.1 with camrl.omega_through_adam",
        ),
    ],
)
def test_the_transfer_options_refuse_a_bad_value_naming_the_valid_ones(changes, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        validate(TrainConfig().replace(**changes))


def test_a_config_written_before_init_was_a_field_reads_as_its_init():
    """`sac.independent_init` (a bool) became `init`: an older config.json compares equal to
    today's config of the same meaning, and loads as it."""
    from camrl_jax.cli import config_from_dict

    stored = json.loads(json.dumps(to_jsonable(dataclasses.asdict(TrainConfig()))))
    del stored["init"]
    for independent, init in ((False, "shared"), (True, "independent")):
        stored["sac"]["independent_init"] = independent
        assert config_differences(stored, TrainConfig(init=init)) == []
        assert config_from_dict(stored) == TrainConfig(init=init)
