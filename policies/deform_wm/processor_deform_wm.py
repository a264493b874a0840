"""Processors for deform_wm: LeRobot's default pipeline (rename, batch, device, normalise /
unnormalise, cpu). With the config's all-IDENTITY normalization_mapping the (un)normalisers
pass values through: the policy scales pixels and actions itself, so its outputs are
already in dataset units and nothing is unnormalised twice."""

from typing import Any

import torch

from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_deform_wm import DeformWMConfig


def make_deform_wm_pre_post_processors(
    config: DeformWMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    return make_default_pre_post_processors(config, dataset_stats)
