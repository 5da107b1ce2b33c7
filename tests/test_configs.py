"""The ml_collections configs turn into typed pipeline configs (experiments.common)."""

import dataclasses
import importlib

import pytest

from experiments import common
from jaxrig import optimize as opt


@pytest.mark.parametrize("name", ["default", "default_gt", "default_threshold", "street", "aerial",
                                  "tiny", "tiny_track"])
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
    # the ablation is the paper's (mapping starts unaligned), not a frozen rig
    assert not pc.align_cameras and pc.optim.lr_rel_rot == config.optim.lr.rel_rot


def test_paper_tables_methods_start_from_the_reconstruct_config():
    """`experiments.paper_tables` scores what `experiments.reconstruct` runs: the default
    config's pipeline (learning rates, capacities, non-keyframe steps), only the pair
    bucket's start scaled with the pixel count and the bootstrap's focal gate with the
    pixel pitch, and each method's one switch on top."""
    from experiments import paper_tables as pt
    from jaxrig import evaluation as ev

    config = importlib.import_module("configs.default").get_config()
    ref = common.pipeline_config(config)
    st = dataclasses.asdict(pt.Settings(width=config.data.width, height=config.data.height))
    assert pt._base_config(st) == ref
    quarter = pt._base_config(dict(st, width=config.data.width // 2,
                                   height=config.data.height // 2))
    assert quarter.optim.max_intersections == config.optim.max_intersections // 4
    assert quarter.bootstrap.max_focal_std == pytest.approx(2 * ref.bootstrap.max_focal_std)
    assert quarter == dataclasses.replace(
        ref, optim=dataclasses.replace(ref.optim,
                                       max_intersections=config.optim.max_intersections // 4),
        bootstrap=quarter.bootstrap)
    assert dataclasses.replace(quarter.bootstrap, max_focal_std=None) == dataclasses.replace(
        ref.bootstrap, max_focal_std=None)
    rs = ev.RunSettings(iters_per_keyframe=3, test_every=6, test_offset=3)
    full = ev._pipeline_config("full", rs, rs.test_every, ref)
    assert full == dataclasses.replace(ref, iters_per_keyframe=3, test_every=6, test_offset=3)
    nm = ev._pipeline_config("no_merging", rs, rs.test_every, ref)
    assert nm == dataclasses.replace(full, insert=dataclasses.replace(ref.insert, merge=False))
    assert ev._pipeline_config("single_ba", rs, rs.test_every, ref).track.single_ba
    # reconstruct's --config.ablation.no_camera_align=True and the table's method agree
    config.ablation.no_camera_align = True
    assert ev._pipeline_config("no_camera_align", rs, rs.test_every, ref) == dataclasses.replace(
        full, align_cameras=False) == dataclasses.replace(
        common.pipeline_config(config), iters_per_keyframe=3, test_every=6, test_offset=3)


def test_insertion_and_depth_source_reach_the_pipeline_config():
    config = importlib.import_module("configs.default").get_config()
    pc = common.pipeline_config(config)
    assert (pc.insert.tau_a, pc.insert.max_samples) == (config.insert.tau_a,
                                                        config.insert.max_samples)
    assert (pc.insert.stochastic, pc.insert.gain) == (config.insert.stochastic,
                                                      config.insert.gain)
    config.insert.stochastic, config.insert.gain = True, 0.75
    assert common.pipeline_config(config).insert == dataclasses.replace(
        pc.insert, stochastic=True, gain=0.75)
    config.insert.gain = 0.0
    with pytest.raises(ValueError, match=r"config\.insert\.gain"):
        common.pipeline_config(config)
    assert pc.depth.source == "sweep"
    config = importlib.import_module("configs.default_gt").get_config()
    config.depth.source = "gt"
    assert common.pipeline_config(config).depth.source == "gt"
    config.pose.source = "track"  # GT depth is metric, tracked poses are not
    with pytest.raises(ValueError, match=r"config\.depth\.source='gt'.*config\.pose\.source"):
        common.pipeline_config(config)


def test_threshold_variant_changes_only_the_candidate_rule_and_capacity():
    base = common.pipeline_config(importlib.import_module("configs.default").get_config())
    paper = common.pipeline_config(
        importlib.import_module("configs.default_threshold").get_config())
    assert base.insert.stochastic and not paper.insert.stochastic
    assert paper.insert.tau_a == 0.2  # the paper's threshold
    assert paper == dataclasses.replace(
        base, insert=dataclasses.replace(base.insert, stochastic=False),
        gaussian_capacity=paper.gaussian_capacity)


def test_gauss_newton_pose_refinement_reaches_the_pipeline_config():
    from jaxrig import pipeline as pl
    from jaxrig import pose_gn

    config = importlib.import_module("configs.default").get_config()
    assert common.pipeline_config(config).pose_gn is None  # off by default
    config.optim.pose_gn_iters, config.optim.pose_gn_extra = 2, 5
    pc = common.pipeline_config(config)
    assert pc.pose_gn == pose_gn.GNConfig(iters=2, rel=False) and pc.pose_gn_extra == 5
    with pytest.raises(ValueError, match=r"pose_gn.*central poses only"):
        dataclasses.replace(pc, pose_gn=pose_gn.GNConfig(rel=True))
    assert isinstance(pc, pl.PipelineConfig)
