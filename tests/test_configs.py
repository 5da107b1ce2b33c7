"""The ml_collections configs turn into typed pipeline configs (experiments.common)."""

import dataclasses
import importlib

import pytest

from experiments import common
from jaxrig import optimize as opt


@pytest.mark.parametrize("name", ["default", "default_gt", "street", "aerial", "tiny",
                                  "tiny_track"])
def test_every_config_builds_a_pipeline_config(name):
    config = importlib.import_module(f"configs.{name}").get_config()
    pc = common.pipeline_config(config)
    assert pc.optim.lod_factors == tuple(config.optim.lod_factors)
    assert pc.scheduler.power == config.scheduler.power


def test_learning_rates_reach_the_optimiser():
    config = importlib.import_module("configs.default").get_config()
    pc = common.pipeline_config(config)
    for k, v in config.optim.lr.items():
        assert getattr(pc.optim, f"lr_{k}") == v, k
    fields = {f.name for f in dataclasses.fields(opt.OptimConfig)}
    assert {f"lr_{k}" for k in config.optim.lr} <= fields
    config.optim.lr.sh_dc = 0.02
    config.ablation.no_camera_align = True
    pc = common.pipeline_config(config)
    assert pc.optim.lr_sh_dc == 0.02
    assert pc.optim.lr_rel_rot == 0.0 and pc.optim.lr_rel_trans == 0.0
