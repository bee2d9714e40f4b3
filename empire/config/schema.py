"""Typed configuration: one frozen dataclass per concern, gathered in `EmpireConfig`.

The YAML presets in `presets/` fill these; `empire.config.load_config` validates every key
against the fields declared here, so a typo fails at load time with the closest valid name.
Defaults are the paper's published settings (`paper` preset); `tiny` overrides what a CPU
run needs to finish in minutes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from empire.config.training import Resources, Stage1Config, Stage2Config, TrainConfig


@dataclass(frozen=True)
class SyntheticConfig:
    """Procedural EgoDex-format recordings (`empire.data.synthetic`)."""

    recordings: int = 8
    seed: int = 0
    splits: tuple[str, ...] = ("part1", "test")
    # Video resolution; intrinsics are EgoDex's, scaled to this size.
    width: int = 256
    height: int = 144
    # Task instances (one per forecasting window) per episode, and episodes per recording.
    windows_per_episode: tuple[int, int] = (1, 3)
    episodes_per_recording: tuple[int, int] = (1, 2)
    # Frames with both hands out of view between two episodes (longer than episode_gap_frames).
    gap_frames: int = 24
    # Tasks whose recordings go only to data.test_splits: the held-out windows' "unseen" tasks
    # (metrics.json analysis.seen_unseen). Off by default; the tiny preset holds one task out.
    unseen_tasks: tuple[str, ...] = ()
    # The fraction of episodes that are one window cut out of a task, its hands moving at the
    # observation, at the horizon and when the episode ends (docs/SYNTHETIC.md). Off by default.
    mid_motion_episodes: float = 0.0


@dataclass(frozen=True)
class DataConfig:
    """EgoDex reading, episode splitting and forecasting windows (paper, Dataset (B))."""

    source_fps: int = 30
    target_fps: int = 12
    # A window spans 5 s: `window_frames` source frames from its observation frame to the
    # last future frame, sampled at target_fps into `future_frames` future poses.
    window_frames: int = 150
    future_frames: int = 60
    # Where windows start in an episode (docs/WINDOWS.md): `stride`, every
    # `window_stride_frames` source frames from the episode's first (0 = window_frames: the
    # paper's non-overlapping windows); `target_fps`, every source frame on the target_fps grid
    # rounded onto the source frames, rint(2.5 k) = 0, 2, 5, 8, 10, ... (the public code's
    # start-frame filter; window_stride_frames is then not used).
    window_grid: str = "stride"
    window_stride_frames: int = 0
    # A hand is valid in a frame when its wrist confidence reaches this and its 21 joints are
    # finite. Files without a /confidences group are judged on finiteness alone.
    min_hand_confidence: float = 0.5
    # Episode rule: a run of at least this many frames with neither hand valid, or a camera
    # jump larger than max_camera_step_m between two frames, ends an episode.
    episode_gap_frames: int = 15
    max_camera_step_m: float = 0.25
    # A window is kept when at least this fraction of its 61 sampled frames has a valid hand
    # and its observation frame has one.
    min_valid_fraction: float = 0.5
    # The observation is a video frame: recordings without video yield no windows unless off.
    require_video: bool = True
    # The stored observation image: resized to this width (aspect kept, intrinsics scaled), JPEG.
    observation_width: int = 640
    jpeg_quality: int = 90
    # Dataset build (jobs/build_dataset.py, one streaming execution): windows per part the
    # workers write (a Parquet file per split and a summary), actor pool sizes, CPUs per actor
    # (fractional, so read tasks keep a CPU on small machines), fit batch size.
    part_windows: int = 256
    fit_workers: int = 2
    depth_workers: int = 1
    # Autoscaling: the pools grow up to these many actors while their input queues and the
    # cluster has room (0 = fixed at fit_workers / depth_workers).
    fit_workers_max: int = 0
    depth_workers_max: int = 0
    cpus_per_actor: float = 1.0
    fit_batch_windows: int = 32
    depth_batch_windows: int = 16
    depth_gpus: float = 0.0  # GPUs per depth actor (a GPU cluster: 1; the encoder then runs on it)
    train_splits: tuple[str, ...] = ("part1", "part2", "part3", "part4", "part5")
    test_splits: tuple[str, ...] = ("test",)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def __post_init__(self) -> None:
        if self.window_frames * self.target_fps != self.future_frames * self.source_fps:
            raise ValueError(
                f"data.window_frames={self.window_frames} at {self.source_fps} fps does not give "
                f"data.future_frames={self.future_frames} at {self.target_fps} fps"
            )
        for name in ("fit", "depth"):
            low, high = getattr(self, f"{name}_workers"), getattr(self, f"{name}_workers_max")
            if low < 1 or (high and high < low):
                raise ValueError(f"data.{name}_workers={low}, data.{name}_workers_max={high}: at least 1 actor, and "
                                 f"the maximum 0 (a fixed pool) or at least data.{name}_workers")
        if self.window_grid not in ("stride", "target_fps"):
            raise ValueError(f"data.window_grid '{self.window_grid}' is not one of ['stride', 'target_fps']")
        if self.window_stride_frames < 0:
            raise ValueError(f"data.window_stride_frames={self.window_stride_frames}: 0 (non-overlapping) or a "
                             f"positive number of source frames")

    @property
    def source_step(self) -> float:
        """Source frames between two sampled frames (2.5 for 30 -> 12 fps)."""
        return self.source_fps / self.target_fps


@dataclass(frozen=True)
class HandsConfig:
    """MANO model and the sequence-level skeleton-to-MANO fit (paper, Dataset (A))."""

    mano_dir: str = ""
    num_pca_comps: int = 15
    fit_iterations: int = 500
    fit_lr: float = 0.01
    weight_joint: float = 100.0
    weight_smooth: float = 0.2
    # Joints below this confidence are left out of the fit. ARKit fingertips often report
    # 0.2-0.5 while tracked, so the threshold is low; invalid frames are always left out.
    min_joint_confidence: float = 0.1


@dataclass(frozen=True)
class PlannerConfig:
    """Stage I planner: PaliGemma-2 with depth and FoV tokens (paper, Method, Stage I)."""

    pretrained: str = "google/paligemma2-3b-mix-224"
    image_size: int = 224
    num_image_tokens: int = 256
    # The paper's Depth Anything 3 (metric, large); transformers' Depth Anything V1/V2
    # checkpoints load too (e.g. depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf, the
    # same ViT-L/14 shape: 16 x 16 x 1024 tokens at 224 px).
    depth_encoder: str = "depth-anything/DA3METRIC-LARGE"
    depth_feature_dim: int = 1024
    depth_grid: int = 16
    depth_layer: int = -1  # backbone layer whose patch tokens are the depth features
    max_plan_tokens: int = 96  # generation stops here; training targets are not cut (public code)
    # H_plan's span: the plan's tokens through </cot> (ours), or through the EOS after it too (the
    # public code's span; the plan's token ids then end with EOS, in the plan cache as well).
    span_eos: bool = False
    max_target_tokens: int = 0  # > 0: cut training plan targets there (a memory guard; 0 = uncut)
    # The caption's wrapping: `plain` (<bos> caption "\n") or `instruction` (the public code's
    # five instruction templates, one drawn per training example, the first at inference).
    caption_template: str = "plain"
    # The architecture a planner is built with when `pretrained` is empty (random init: tiny
    # tests, the meta-device parameter count). The defaults are paligemma2-3b-mix-224's: a
    # Gemma-2-2B decoder and a SigLIP-So400m/14 encoder; a loaded checkpoint brings its own.
    vocab_size: int = 257216
    text_hidden_size: int = 2304
    text_intermediate_size: int = 9216
    text_layers: int = 26
    text_heads: int = 8
    text_kv_heads: int = 4
    text_head_dim: int = 256
    vision_hidden_size: int = 1152
    vision_intermediate_size: int = 4304
    vision_layers: int = 27
    vision_heads: int = 16
    patch_size: int = 14
    depth_mapper_hidden: int = 4608  # the release's MLP 1024 -> 4608 -> 2304
    # The parts of the multimodal prefix Z, in eq. 1's order (the ablations leave some out:
    # the caption-only baseline sees ("rgb", "caption"), the plan-without-depth rows no depth).
    prefix: tuple[str, ...] = ("rgb", "depth", "caption", "fov")

    def __post_init__(self) -> None:
        parts = ("rgb", "depth", "caption", "fov")
        if "caption" not in self.prefix or any(p not in parts for p in self.prefix) \
                or list(self.prefix) != [p for p in parts if p in self.prefix]:
            raise ValueError(f"planner.prefix {list(self.prefix)} must hold 'caption' and keep eq. 1's order "
                             f"{list(parts)} (each at most once)")
        if self.caption_template not in ("plain", "instruction"):
            raise ValueError(f"planner.caption_template '{self.caption_template}' is not one of ['plain', 'instruction']")


@dataclass(frozen=True)
class ActorConfig:
    """Stage II actor: flow-matching DiT (paper, Method, Stage II; DiT-B) and its sampler."""

    depth: int = 12
    width: int = 768
    heads: int = 12
    condition_dropout: float = 0.1
    # What the actor predicts per hand and frame (empire.hands.representation): `absolute`
    # (wrist translation + axis-angle, 15 finger axis-angles), `rot6d` (the same rotations as
    # continuous 6D), `delta_euler` (the public code: step-relative wrist translation and
    # rotation, XYZ Euler angles, absolute finger Euler angles).
    representation: str = "absolute"
    # Sampling: Euler steps (the paper: 4) and classifier-free guidance (0 = off; the public
    # evaluation script uses 10 steps with guidance 5).
    euler_steps: int = 4
    cfg_scale: float = 0.0
    # The actor's cross-attention also reads the window's depth features, through a projection
    # of its own (Table 4's "+ depth (cross-attention)" row; the planner's prefix then has no depth).
    depth_cross_attention: bool = False

    def __post_init__(self) -> None:
        from empire.hands.representation import REPRESENTATIONS  # the one list of names

        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"actor.representation '{self.representation}' is not one of {sorted(REPRESENTATIONS)}")
        if self.euler_steps < 1:
            raise ValueError(f"actor.euler_steps must be at least 1, got {self.euler_steps}")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol (paper, Experiment, Evaluation Protocol and Metrics)."""

    num_samples: int = 8  # K samples per window (best-of-K and the deployable choice)
    euler_steps: int = 4
    cfg_scale: float = 0.0  # classifier-free guidance (0 = off; the public script: 10 steps, 5)
    splits: tuple[str, ...] = ()  # empty: data.test_splits
    resources: Resources = field(default_factory=Resources)  # inference actors of jobs/evaluate.py
    bf16: bool = True  # on GPU
    batch_size: int = 16  # windows per planner/actor call
    # Windows per written part (one summary each; a killed evaluation loses at most the parts in flight).
    part_windows: int = 256
    renders: int = 4  # windows drawn as PNG and MP4 (observation and later video frames)
    # Also a Rerun recording (OUT/rerun/<window>.rrd, docs/RERUN.md) of each rendered window;
    # its inference actors then keep those windows' K samples (OUT/rerun/samples/).
    rerun: bool = False
    seed: int = 0
    # A LEAK, off by default: give the actor the ground truth's future validity mask, as the public
    # evaluation script does (its `x_mask`), instead of all ones. A deployed model does not know
    # which future frames will be tracked; on only to reproduce the public numbers and measure
    # what the leak is worth (docs/EVALUATION.md).
    leak_future_mask: bool = False
    # Named samplers scored besides the configured one (euler_steps, cfg_scale) on the same windows,
    # plans and seeds, each a block of metrics.json's `protocols` (empire.eval.protocols: "paper",
    # 4 steps without guidance; "public", the public evaluation script's 10 steps with guidance 5).
    protocols: tuple[str, ...] = ("paper", "public")
    # Another method's predictions (jobs/evaluate.py --predictions): the paper's Being-H0 options.
    anchor_wrist: bool = False  # move each hand's first valid wrist onto the ground truth
    joint_order: tuple[int, ...] = ()  # their joint j is our joint joint_order[j] (empty: ours, OpenPose)

    def __post_init__(self) -> None:
        from empire.eval.protocols import check

        check(self.protocols)


@dataclass(frozen=True)
class PlanCacheConfig:
    """The frozen Stage-I planner's predicted plan per window, Stage II's condition (jobs/plan_cache.py)."""

    splits: tuple[str, ...] = ()  # empty: data.train_splits (the windows Stage II trains on)
    # Planner actors in the Ray Data pool (one GPU each on GPU nodes).
    resources: Resources = field(default_factory=Resources)
    bf16: bool = True  # on GPU
    batch_size: int = 32  # windows per generate call
    # Windows per part written (one summary each; a killed job loses at most the parts in flight).
    part_windows: int = 512
    # Also cache H_plan (float16, up to 440 KB a window at paper scale); without it Stage II
    # re-encodes prefix + cached plan with the frozen planner, as the paper writes H.
    keep_hidden: bool = False


@dataclass(frozen=True)
class ServeConfig:
    """Ray Serve deployments of planner and actor."""

    host: str = "127.0.0.1"
    port: int = 8000
    planner_replicas: int = 1
    actor_replicas: int = 1


@dataclass(frozen=True)
class AnnotateConfig:
    """Caption / plan / consistency annotation (paper, Dataset (C); jobs/annotate.py)."""

    backend: str = "sidecar"
    sidecar_path: str = ""  # annotations.jsonl (or its folder) for the sidecar backend
    caption_model: str = "Qwen/Qwen2.5-VL-7B-Instruct"
    consistency_model: str = "Qwen/Qwen3-30B-A3B-Instruct-2507"
    frames_fps: int = 3
    frame_width: int = 448  # frames are resized to this width before the VLM's own processor
    max_new_tokens: int = 256
    batch_size: int = 4
    max_retries: int = 2
    # openai backend: any OpenAI-compatible chat-completions server (vLLM, transformers serve).
    openai_base_url: str = "http://127.0.0.1:8000/v1"
    openai_api_key_env: str = "OPENAI_API_KEY"
    max_concurrency: int = 8
    request_timeout_s: float = 120.0
    http_retries: int = 3
    vllm_engines: int = 1  # vllm backend: vLLM engine actors per step (3 steps), one GPU each
    prompt_version: int = 1
    # Windows per written part: a killed run loses at most the parts in flight.
    part_windows: int = 256
    # The annotation actors of the streaming execution (sidecar, transformers, openai backends):
    # each holds the backend (its models loaded once). vllm / ray_http: only `cpus` applies, to
    # the tasks that read the frames (their engines are per step: vllm_engines, max_concurrency).
    resources: Resources = field(default_factory=lambda: Resources(workers=1, cpus=1.0, gpus=0.0))


@dataclass(frozen=True)
class TrackingConfig:
    """MLflow: SQLite under the run directory unless MLFLOW_TRACKING_URI names a server."""

    experiment: str = "empire"
    tracking_uri: str = ""


@dataclass(frozen=True)
class EmpireConfig:
    preset: str = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    hands: HandsConfig = field(default_factory=HandsConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    plan_cache: PlanCacheConfig = field(default_factory=PlanCacheConfig)
    serve: ServeConfig = field(default_factory=ServeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
