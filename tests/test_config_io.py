"""One serialisation for the typed configs: to_dict / from_dict round trips, tuples, nesting, unknown keys."""

from __future__ import annotations

import dataclasses
import json
import typing

import pytest

from qwm_newton.config_io import from_dict, to_dict
from qwm_newton.errors import QwmInputError
from qwm_newton.learning.ppo import PPOConfig
from qwm_newton.learning.qwm_trainer import QWMTrainConfig
from qwm_newton.learning.world_model.config import WorldModelConfig, preset


def test_every_config_round_trips_through_json():
    world_model = dataclasses.replace(preset("smoke"), reward_scale=50.0)
    for config in (world_model, PPOConfig(actor_hidden_dims=(64, 32)), QWMTrainConfig(overrides=("a.b=1",))):
        text = json.dumps(to_dict(config))
        assert from_dict(type(config), json.loads(text)) == config
    # tuples come back as tuples, nested sections as their dataclasses
    assert from_dict(PPOConfig, {"actor_hidden_dims": [8, 4]}).actor_hidden_dims == (8, 4)
    assert from_dict(WorldModelConfig, {"rssm": {"deter": 7}}).rssm.deter == 7


def test_unknown_keys_are_refused_with_where_they_were():
    with pytest.raises(QwmInputError, match="unknown PPO config key\\(s\\): nope"):
        PPOConfig.from_dict({"nope": 1})
    with pytest.raises(QwmInputError, match="unknown world-model config 'rssm' key\\(s\\): depth"):
        WorldModelConfig.from_dict({"rssm": {"depth": 3}})
    with pytest.raises(QwmInputError, match="must be a mapping"):
        WorldModelConfig.from_dict({"rssm": 3})


@pytest.mark.parametrize(
    "section, key, bad",
    [("behavior", "actor_gradient", "backprop"), ("heads", "reward_head", "mse"), ("behavior", "critic_head", "twohot"),
     ("arn", "statistic", "mean")],
)
def test_a_literal_field_takes_only_the_values_its_annotation_lists(section, key, bad):
    from qwm_newton.learning.world_model.config import WorldModelConfig

    with pytest.raises(QwmInputError, match=rf"config field {section}\.{key} must be .* not '{bad}'"):
        WorldModelConfig.from_dict({section: {key: bad}})
    allowed = typing.get_args(typing.get_type_hints(type(getattr(WorldModelConfig(), section)))[key])
    for good in allowed:  # every listed value passes
        assert getattr(getattr(WorldModelConfig.from_dict({section: {key: good}}), section), key) == good
