import dataclasses

import pytest

from empire.config import ConfigError, EmpireConfig, available_presets, load_config, save_config


def test_presets_exist_and_paper_holds_the_published_settings():
    assert {"paper", "tiny"} <= set(available_presets())
    cfg = load_config("paper")
    assert cfg.preset == "paper"
    assert (cfg.data.window_frames, cfg.data.future_frames, cfg.data.source_fps, cfg.data.target_fps) == (150, 60, 30, 12)
    assert (cfg.hands.num_pca_comps, cfg.hands.fit_iterations, cfg.hands.fit_lr) == (15, 500, 0.01)
    assert (cfg.hands.weight_joint, cfg.hands.weight_smooth) == (100.0, 0.2)
    assert (cfg.stage1.lr, cfg.stage1.global_batch_size, cfg.train.weight_decay) == (1e-5, 64, 0.1)
    assert (cfg.stage2.epochs, cfg.stage2.lr, cfg.stage2.global_batch_size, cfg.stage2.micro_batch) == (4, 1e-4, 64, 4)
    assert cfg.stage1.resources.workers == cfg.stage2.resources.workers == 8 and cfg.stage2.resources.gpus == 1
    assert (cfg.actor.depth, cfg.actor.width, cfg.actor.heads) == (12, 768, 12)
    assert cfg.eval.num_samples == 8
    assert cfg.data.train_splits == ("part1", "part2", "part3", "part4", "part5")


def test_tiny_inherits_paper_and_overrides_what_cpu_needs():
    paper, tiny = load_config("paper"), load_config("tiny")
    assert tiny.preset == "tiny"
    assert tiny.data.window_frames == paper.data.window_frames  # inherited
    assert not tiny.stage1.resources.use_gpu and paper.stage1.resources.use_gpu
    assert not tiny.plan_cache.resources.use_gpu and paper.plan_cache.resources.use_gpu
    assert tiny.actor.width < paper.actor.width


def test_overrides_are_typed():
    cfg = load_config("tiny", ["data.min_hand_confidence=0.7", "train.zero_stage=3",
                               "data.synthetic.splits=[part2,test]", "data.require_video=false"])
    assert cfg.data.min_hand_confidence == 0.7
    assert cfg.train.zero_stage == 3
    assert cfg.data.synthetic.splits == ("part2", "test")
    assert cfg.data.require_video is False


def test_unknown_key_names_the_closest_valid_one():
    with pytest.raises(ConfigError, match=r"data\.window_frame.*did you mean 'data\.window_frames'"):
        load_config("tiny", ["data.window_frame=10"])
    with pytest.raises(ConfigError, match="did you mean 'planner'"):
        load_config("tiny", ["planer.image_size=10"])


def test_unknown_preset_suggests(tmp_path):
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        load_config("tinyy")


def test_wrong_types_fail_with_the_key():
    with pytest.raises(ConfigError, match="train.zero_stage: expected an integer"):
        load_config("tiny", ["train.zero_stage=two"])
    with pytest.raises(ConfigError, match="data.require_video: expected true/false"):
        load_config("tiny", ["data.require_video=3"])


def test_inconsistent_window_lengths_fail():
    with pytest.raises(ConfigError, match="does not give data.future_frames"):
        load_config("tiny", ["data.future_frames=50"])


def test_yaml_file_inherits_preset_and_expands_env(tmp_path, monkeypatch):
    child = tmp_path / "mine.yaml"
    child.write_text("inherit: tiny\nhands:\n  mano_dir: ${MANO_HOME}/models\n")
    monkeypatch.setenv("MANO_HOME", "/opt/mano")
    cfg = load_config(child)
    assert cfg.hands.mano_dir == "/opt/mano/models"
    assert cfg.actor.width == load_config("tiny").actor.width
    monkeypatch.delenv("MANO_HOME")
    with pytest.raises(ConfigError, match=r"\$\{MANO_HOME\} is not set"):
        load_config(child)


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config("tiny", ["data.synthetic.recordings=3"])
    path = save_config(cfg, tmp_path / "config.yaml")
    again = load_config(path)
    assert again == cfg
    assert isinstance(again, EmpireConfig) and dataclasses.is_dataclass(again)


def test_actor_pools_autoscale_between_their_bounds_and_training_groups_stay_fixed():
    from empire.cluster import actor_pool, job_demands

    cfg = load_config("tiny", ["plan_cache.resources.max_workers=3", "data.fit_workers=1", "data.fit_workers_max=2"])
    pool = actor_pool(cfg.plan_cache.resources.workers, cfg.plan_cache.resources.max_workers)
    assert (pool.min_size, pool.max_size) == (1, 3)
    fixed = actor_pool(cfg.data.depth_workers, cfg.data.depth_workers_max)
    assert fixed.min_size == fixed.max_size == cfg.data.depth_workers
    # What must fit at once is the pools' starting size; Ray Data adds actors where there is room.
    assert [d.count for d in job_demands("build_dataset", cfg)][1] == 1
    with pytest.raises(ConfigError, match="max_workers=1 is below workers=2"):
        load_config("tiny", ["eval.resources.workers=2", "eval.resources.max_workers=1"])
    with pytest.raises(ConfigError, match="data.fit_workers_max=1: .* at least data.fit_workers"):
        load_config("tiny", ["data.fit_workers=2", "data.fit_workers_max=1"])
    for stage in ("stage1", "stage2"):
        with pytest.raises(ConfigError, match="a training stage's worker group is fixed"):
            load_config("tiny", [f"{stage}.resources.max_workers=4"])


def test_the_evaluation_scores_the_paper_and_the_public_sampler_by_name():
    from empire.eval import protocols

    cfg = load_config("paper")
    assert cfg.eval.protocols == ("paper", "public") and (cfg.eval.euler_steps, cfg.eval.cfg_scale) == (4, 0.0)
    # The configured sampler is the paper's: only the public one is sampled besides it.
    assert protocols.extra(cfg.eval.protocols, 4, 0.0) == {"public": {"euler_steps": 10, "cfg_scale": 5.0}}
    assert protocols.extra(cfg.eval.protocols, 10, 5.0) == {"paper": {"euler_steps": 4, "cfg_scale": 0.0}}
    assert protocols.extra(cfg.eval.protocols, 6, 2.0) == {"paper": {"euler_steps": 4, "cfg_scale": 0.0},
                                                           "public": {"euler_steps": 10, "cfg_scale": 5.0}}
    assert protocols.configured_name(6, 2.0) == "configured"
    assert protocols.extra((), 4, 0.0) == {}
    with pytest.raises(ConfigError, match="eval.protocols must name each of"):
        load_config("tiny", ["eval.protocols=[paper,openpi]"])
