"""Hydra's structured-config schema of lalo-train's config (Hydra docs, "Structured Configs > Schema").

conf/config.yaml's defaults list starts with ``base_config``, the dataclass :class:`TrainConfig` stored in Hydra's
ConfigStore: every group file (conf/env, conf/reward, conf/randomization, conf/agent, ...) and every command-line
override is merged into it, so Hydra itself rejects a wrong type or an unknown key (``lalo-train
env.commands.foo=1``) when it composes the config, and ``lalo-train --cfg job`` shows every setting with its
default. The YAML files stay the user-facing defaults and documentation (and stay plain YAML: the schema is named
once, in config.yaml).

=================  ==========================================================================================
key                dataclass
=================  ==========================================================================================
env                :class:`lalo.env.config.EnvSettings`
reward             :func:`lalo.env.rewards.reward_schema` (one dataclass per registered term function)
randomization      :class:`lalo.env.randomization.RandomizationConfig`
agent              :class:`lalo.learning.agent_config.AgentConfig`
variant, recipe    :class:`VariantConfig`, :class:`RecipeConfig`
=================  ==========================================================================================

:func:`register_schemas` runs when this module is imported (:mod:`lalo.learning.launch` imports it); call it again
after registering a reward term of your own, so that the schema knows it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from lalo.env.config import EnvSettings
from lalo.env.randomization import RandomizationConfig
from lalo.env.rewards import reward_schema
from lalo.learning.agent_config import AgentConfig

__all__ = ["SCHEMA_NAME", "RecipeConfig", "TrainConfig", "VariantConfig", "register_schemas", "train_schema"]

SCHEMA_NAME = "base_config"
"""The schema's name in Hydra's ConfigStore: the first entry of conf/config.yaml's defaults list."""


@dataclass
class VariantConfig:
    """``variant`` (conf/variant/*.yaml): the §IV-B ablation arm."""

    name: str = MISSING
    base_height_weight: float = 2.0   # the weight of reward.terms.base_height_tracking in this variant


@dataclass
class RecipeConfig:
    """``recipe`` (conf/recipe/*.yaml): the command mix and reward recipe."""

    name: str = MISSING


@dataclass
class TrainConfig:
    """What lalo-train runs with (conf/config.yaml documents the top-level keys; their values live there)."""

    seed: int = MISSING
    device: str = MISSING
    num_envs: int = MISSING
    max_iterations: int = MISSING
    max_wall_s: Optional[float] = None
    save_interval: int = MISSING
    resume: Optional[str] = None
    export: bool = MISSING
    console: str = MISSING
    profile_iterations: int = MISSING
    run_name: str = MISSING
    env: EnvSettings = field(default_factory=EnvSettings)
    reward: Any = None   # typed by train_schema(): the registered reward terms
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    variant: VariantConfig = field(default_factory=VariantConfig)
    recipe: RecipeConfig = field(default_factory=RecipeConfig)


def train_schema() -> type:
    """:class:`TrainConfig` with ``reward`` typed by the reward terms registered now (:func:`reward_schema`)."""
    reward = reward_schema()
    return dataclasses.make_dataclass("TrainConfig", [("reward", reward, field(default_factory=reward))],
                                      bases=(TrainConfig,))


def register_schemas() -> None:
    """Store :func:`train_schema` in Hydra's ConfigStore as :data:`SCHEMA_NAME` (again: it follows the registry)."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=train_schema(), provider="lalo")


register_schemas()
