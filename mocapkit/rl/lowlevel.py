"""The low-level tracking policy trainer (`train lowlevel`): V-MPO on the batched tracking
environment, through the shared training loop.

One training step = one `vmpo.update`: every process collects an unroll of ``vmpo.unroll`` steps
on its own ``batch_size`` environments with the target policy (`RolloutCollector`), then the
loop's optimizer step computes `VMPOLearner.loss`, all-reduces the gradients (DDP under
torchrun: gloo on CPU, nccl on CUDA) and steps Adam; every ``target_update_period`` updates the
target policy is refreshed from the online one.
Checkpoints hold every rank's environments (`RolloutCollector.state_dict`), so a resumed run
continues exactly (same world size; otherwise its environments restart from the seed).

Evaluation (RUN/metrics.json, and log.csv's ``val_*`` columns every ``eval_every`` updates):
one episode from the first frame of every clip with the online policy's mean action, and the
same with zero actions (`rollout.evaluate_from_clip_starts`).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from mocapkit.checks import above, at_least, check_fields, one_of, optional
from mocapkit.clip import Clip
from mocapkit.envs.rewards import REWARD_TERMS
from mocapkit.envs.tracking import (
    TrackingEnv,
    TrackingEnvConfig,
    observation_sizes,
    value_observation_names,
)
from mocapkit.errors import UsageError
from mocapkit.kinematics import v2020
from mocapkit.rl.dagger import DaggerConfig, build_teacher, distil, pretrain_on_references
from mocapkit.rl.networks import ComicPolicy, LatentPolicy, ObservationLayout, ValueNetwork
from mocapkit.rl.ppo import PPOConfig, check_whole_iterations
from mocapkit.rl.rollout import RolloutCollector, evaluate_from_clip_starts, evaluate_tracking
from mocapkit.rl.tracking_ppo import TrackingPPOCollector, TrackingPPOLearner
from mocapkit.rl.vmpo import VMPOConfig, VMPOLearner, update
from mocapkit.train.config import TrainConfig, replace_config
from mocapkit.train.distributed import DistContext
from mocapkit.train.loop import LoopResult, train_loop
from mocapkit.train.run_dir import RunDir
from mocapkit.train.sampling import callable_batches, stream_seed

POLICIES = ("vmpo-latent", "comic")
ALGORITHMS = ("vmpo", "ppo")
COMIC_REFERENCE_OBSERVATIONS: tuple[str, ...] = (
    "reference_rel_joints", "reference_rel_bodies_pos_local", "reference_rel_root_quat",
    "reference_rel_root_pos_local",
)
"""What the CoMic-style encoder sees of the next 5 reference frames (besides proprioception)."""
ENV_STREAM = 2
"""`stream_seed` key of the environments' episode starts."""
BC_STREAM = 4
"""`stream_seed` key of the reference pretraining's minibatches."""
DAGGER_STREAM = 5
"""`stream_seed` key of the distillation's environments, teacher and minibatches."""
DAGGER_DIR = "dagger"
"""The run's folder of the distillation's rounds (`dagger.distil`)."""


@dataclass
class LowLevelTrainConfig(TrainConfig):
    """`train lowlevel` (paper App. C: V-MPO, 4 x 1024 D2RL MLPs, lr 1e-4, 160 trajectories x
    32 steps per update, ~10B samples).

    steps: V-MPO updates (PPO: minibatch steps). batch_size: environments per process =
    trajectories per update and process (log.csv's samples_per_s counts environment steps).
    val_clips: comma-separated clip ids held out of training and evaluated apart (``heldout_*``
    figures). num_workers is not used.
    """

    steps: int = 2_000_000  # x 160 x 32 samples = the paper's ~10B
    batch_size: int = 16
    lr: float = 1e-4
    warmup_steps: int = 0
    policy: str = "vmpo-latent"  # vmpo-latent | comic
    hidden: int = 1024
    layers: int = 4
    latent_dim: int | None = None  # size of the reference latents (set from --latents)
    latent_offset: int = 1  # k of z_{t+k}
    termination_threshold: float = 0.3
    eval_termination_threshold: float = 0.3  # the evaluations' (dm_control's and the paper's)
    time_limit: float | None = None  # seconds; None: episodes end at failure or clip end
    min_steps: int = 10  # shortest possible episode (starts leave room for it)
    comic_latent_dim: int = 60  # comic policy: size of the encoder's latent
    eval_envs: int = 64  # humanoids stepped at once by the evaluations
    eval_episodes: int = 32  # tracking evaluation: episodes on the training clips
    eval_seconds: float = 10.0  # tracking evaluation: seconds per episode (or to a clip's end)
    data: str | None = None  # the motion dataset (absolute path; `--resume` reads it)
    latents: str | None = None  # the latent dataset (absolute path)
    vmpo: VMPOConfig = field(default_factory=VMPOConfig)
    algorithm: str = "vmpo"  # vmpo (the paper's) | ppo (`tracking_ppo`, the cpu preset's)
    ppo: PPOConfig = field(default_factory=lambda: PPOConfig(
        unroll=32, epochs=5, minibatches=4, gamma=0.95, reward_scale=1.0, init_std=0.1))
    residual_actions: bool = True  # ppo: actions relative to the current pose (`tracking_ppo`)
    bc_steps: int = 0  # ppo: steps pretraining the policy on the references (`tracking_ppo`)
    bc_lead: int = 2  # ppo: frames ahead of the reference pose that pretraining aims at
    assist_iterations: int = 0  # ppo: iterations the root assist (`envs.assist`) anneals over
    dagger: DaggerConfig = field(default_factory=DaggerConfig)  # ppo: distil a teacher first
    teacher_processes: int = 1  # the planning teacher's processes (no change to the numbers)
    preset: str | None = None  # the defaults started from: paper | cpu (`LOWLEVEL_PRESETS`)

    kind: typing.ClassVar[str] = "lowlevel"
    ADDED_DEFAULTS: typing.ClassVar[dict[str, Any]] = {
        "algorithm": "vmpo", "residual_actions": True, "bc_steps": 0, "bc_lead": 2,
        "preset": None, "eval_episodes": 32, "eval_seconds": 10.0,
        "eval_termination_threshold": 0.3, "assist_iterations": 0,
        "dagger": dataclasses.asdict(DaggerConfig()), "teacher_processes": 1,
        "ppo": dataclasses.asdict(PPOConfig(unroll=32, epochs=5, minibatches=4, gamma=0.95,
                                            reward_scale=1.0, init_std=0.1)),
    }
    """Settings added with the cpu preset (`train.config.key_dict`): at these values they change
    no stage key and no resume check, and old runs read them as these."""
    large_work: typing.ClassVar[bool] = False  # small-batch acting: scale out with processes
    step_unit: typing.ClassVar[str] = "V-MPO updates"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.policy not in POLICIES:
            raise UsageError(f"--policy-kind must be one of {', '.join(POLICIES)}, not "
                             f"{self.policy!r}")
        check_fields(self, algorithm=one_of(*ALGORITHMS),
                     preset=optional(one_of(*LOWLEVEL_PRESETS)),
                     hidden=at_least(1), layers=at_least(1),
                     latent_dim=optional(at_least(1)), latent_offset=at_least(0),
                     termination_threshold=above(0.0),
                     eval_termination_threshold=above(0.0), time_limit=optional(above(0.0)),
                     min_steps=at_least(1), comic_latent_dim=at_least(1), eval_envs=at_least(1),
                     eval_episodes=at_least(1), eval_seconds=above(0.0), bc_steps=at_least(0),
                     teacher_processes=at_least(1),
                     assist_iterations=at_least(0),
                     bc_lead=at_least(1))

        if self.assist_iterations and self.algorithm != "ppo":
            raise UsageError("--assist-iterations needs the PPO recipe (--preset cpu)")
        if self.dagger.rounds and self.algorithm != "ppo":
            raise UsageError("--dagger-rounds needs the PPO recipe (--preset cpu)")
        if self.algorithm == "ppo":
            if self.policy != "vmpo-latent":
                raise UsageError("--policy-kind comic trains with V-MPO only (--preset paper)")
            check_whole_iterations(self, self.ppo, self.batch_size)

    @property
    def samples_per_step(self) -> float:
        """Environment samples per loop step and process (a PPO iteration's samples are
        spread over its epochs x minibatches steps)."""
        if self.algorithm == "ppo":
            return self.batch_size * self.ppo.unroll / self.ppo.steps_per_iteration
        return self.batch_size * self.vmpo.unroll

    def env_config(self) -> TrackingEnvConfig:
        references = COMIC_REFERENCE_OBSERVATIONS if self.policy == "comic" else ()
        return TrackingEnvConfig(latent_offset=self.latent_offset,
                                 latent_dim=self.latent_dim or 0,
                                 termination_threshold=self.termination_threshold,
                                 min_steps=self.min_steps, time_limit=self.time_limit,
                                 reference_observations=references)

    def eval_env_config(self) -> TrackingEnvConfig:
        """`env_config` with the evaluations' termination threshold (0.3 unless set: a run
        trained with a looser one is still measured as the paper measures)."""
        return dataclasses.replace(self.env_config(),
                                   termination_threshold=self.eval_termination_threshold)


LOWLEVEL_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "batch_size": 160, "hidden": 1024, "layers": 4, "lr": 1e-4,
        "vmpo.epsilon_eta": 0.1, "vmpo.epsilon_alpha_mu": 0.1, "vmpo.epsilon_alpha_sigma": 1e-5,
        "vmpo.init_eta": 1.0, "vmpo.init_alpha_mu": 1.0, "vmpo.init_alpha_sigma": 1.0,
        "vmpo.gamma": 0.95, "vmpo.unroll": 32,
    },
    "cpu": {
        "algorithm": "ppo", "batch_size": 128, "hidden": 512, "layers": 2, "lr": 1e-4,
        "ppo.init_std": 0.2, "ppo.epochs": 3,
        "steps": 12 * 5000, "checkpoint_every": 12 * 50, "eval_every": 12 * 50,
        "residual_actions": True, "bc_steps": 2000,
    },
}
"""`train lowlevel --preset NAME`: the settings that differ from `LowLevelTrainConfig`'s
defaults. ``paper``: the paper's public config (V-MPO, 4 x 1024, 160 trajectories x 32 steps
per update, lr 1e-4, KL bounds eta 0.1 / mu 0.1 / sigma 1e-5, every dual starting at 1.0, gamma
0.95). ``cpu``: PPO (`tracking_ppo`) with normalised inputs, actions relative to the current
pose and 2,000 steps of pretraining on reference-following controls, on 2 x 512 ELU networks,
128 humanoids x 32 steps per iteration, 3 epochs of 4 minibatches, lr 1e-4, initial action std
0.2 (docs/lowlevel.md: the pilots behind each choice)."""


def lowlevel_preset(name: str, **overrides: Any) -> "LowLevelTrainConfig":
    """The `LowLevelTrainConfig` of preset ``name``, then ``overrides`` (`replace_config`)."""
    if name not in LOWLEVEL_PRESETS:
        raise UsageError(f"--preset {name!r}: must be one of {', '.join(LOWLEVEL_PRESETS)}")
    return replace_config(replace_config(LowLevelTrainConfig(preset=name),
                                         **LOWLEVEL_PRESETS[name]), **overrides)


def observation_layout(env_config: TrackingEnvConfig) -> ObservationLayout:
    """The value observations of a `TrackingEnv` with ``env_config``, in its order (without
    building one)."""
    return ObservationLayout.of(observation_sizes(env_config), value_observation_names(env_config))


def build_learner(config: LowLevelTrainConfig
                  ) -> tuple[VMPOLearner | TrackingPPOLearner, ObservationLayout]:
    """The (untrained) learner of ``config`` and the observation layout it reads; its
    ``policy`` is the network a trained run deploys (`rl.policy.load_lowlevel`)."""
    env_config = config.env_config()
    layout = observation_layout(env_config)
    if config.algorithm == "ppo":
        ppo = dataclasses.replace(config.ppo, hidden=config.hidden, layers=config.layers)
        return TrackingPPOLearner(layout, ppo, config.residual_actions), layout
    vmpo = config.vmpo
    if config.policy == "comic":
        policy = ComicPolicy(layout, env_config.reference_observations, config.hidden,
                             config.layers, v2020.NU, vmpo.init_std, vmpo.min_std,
                             config.comic_latent_dim)
    else:
        policy = LatentPolicy(layout, config.hidden, config.layers, v2020.NU, vmpo.init_std,
                              vmpo.min_std)
    value = ValueNetwork(layout, config.hidden, config.layers, len(REWARD_TERMS))
    return VMPOLearner(policy, value, vmpo), layout


@dataclass
class LowLevelData:
    """What `fit_lowlevel` learns from: reference ``clips`` (`references.REFERENCE_ARRAYS`, one
    dt), their per-clip ``latents`` (T_c, latent_dim) (None: the comic policy, which does not
    read them), and the ``provenance`` to record; ``val_clips`` / ``val_latents``: held-out
    clips, only evaluated."""

    clips: Sequence[Clip]
    latents: Sequence[np.ndarray] | None = None
    provenance: dict[str, str] = field(default_factory=dict)
    val_clips: Sequence[Clip] = ()
    val_latents: Sequence[np.ndarray] | None = None


def fit_lowlevel(config: LowLevelTrainConfig, data: LowLevelData, run: RunDir, ctx: DistContext
                 ) -> dict[str, Any]:
    """Train the low-level policy with V-MPO, then evaluate it and zero actions from every
    clip's first frame (metrics ``eval_*``, ``zero_action_*``, ``env_samples``)."""
    learner, result, evaluate = run_vmpo(config, data, run, ctx)
    if not ctx.is_main:
        return {}
    learner.eval()
    with torch.no_grad():
        # the loop's last validation pass ran on the final model if it ran any step
        trained = evaluate.latest or evaluate(learner)
        zero = evaluate.actor(lambda vectors: torch.zeros(len(vectors), v2020.NU))
    return {**result.summary(),
            "env_samples": int(result.step * config.samples_per_step * ctx.world_size),
            **{f"eval_{k}": v for k, v in trained.items()},
            **{f"zero_action_{k}": v for k, v in zero.items() if k != "episodes"}}


class LowLevelEvaluation:
    """A learner's policy mean (``self(learner)``; the last result is ``latest``) or any actor
    (`actor`), evaluated two ways: one episode from the first frame of every training clip
    (`rollout.evaluate_from_clip_starts`: ``reward_per_step``, ``episode_length``, ...), and
    `rollout.evaluate_tracking` from random frames over ``eval_seconds`` on the training clips
    (``tracking_*``) and on the held-out clips (``heldout_*``, when there are any)."""

    def __init__(self, config: LowLevelTrainConfig, data: LowLevelData, layout: ObservationLayout,
                 device: torch.device):
        self.config, self.data, self.layout, self.device = config, data, layout, device
        self.latest: dict[str, float] = {}

    def actor(self, actor) -> dict[str, float]:
        config, data = self.config, self.data
        env_config = config.eval_env_config()
        figures = evaluate_from_clip_starts(actor, data.clips, data.latents, env_config,
                                            self.layout, config.eval_envs)
        sets = [("tracking", data.clips, data.latents, config.eval_episodes)]
        if data.val_clips:
            sets.append(("heldout", data.val_clips, data.val_latents,
                         max(len(data.val_clips), config.eval_episodes // 2)))
        for prefix, clips, latents, episodes in sets:
            tracking = evaluate_tracking(actor, clips, latents, env_config, self.layout,
                                         episodes, config.eval_seconds, seed=config.seed,
                                         max_envs=config.eval_envs)
            figures.update({f"{prefix}_{k}": v for k, v in tracking.items()})
        return figures

    def __call__(self, learner: VMPOLearner | TrackingPPOLearner) -> dict[str, float]:
        self.latest = self.actor(lambda vectors: learner.policy(vectors.to(self.device)).mean)
        return self.latest


def distil_teacher(config: LowLevelTrainConfig, data: LowLevelData, learner: TrackingPPOLearner,
                   layout: ObservationLayout, run: RunDir, ctx: DistContext,
                   evaluate: "LowLevelEvaluation") -> None:
    """``config.dagger``'s rounds (`dagger.distil`) on ``dagger.humanoids`` humanoids of the
    training clips, kept in RUN/dagger/ (a rerun continues them), each followed by the run's
    evaluation (RUN/dagger/rounds.csv). One process only: the ranks would fit apart."""
    if ctx.world_size > 1:
        raise UsageError("--dagger-rounds runs in one process (not under torchrun)")
    dagger = config.dagger
    seed = stream_seed(config.seed, DAGGER_STREAM)
    env = TrackingEnv(data.clips, dagger.humanoids, config.env_config(), latents=data.latents,
                      seed=seed)
    teacher = build_teacher(dagger, env, seed, config.teacher_processes)
    try:
        distil(learner, env, layout, teacher, dagger, seed, run.path / DAGGER_DIR,
               evaluate=evaluate, report=lambda line: print(f"dagger: {line}", flush=True))
    finally:
        teacher.close()


def run_vmpo(config: LowLevelTrainConfig, data: LowLevelData, run: RunDir, ctx: DistContext
             ) -> tuple[VMPOLearner | TrackingPPOLearner, LoopResult, LowLevelEvaluation]:
    """The RL training of `fit_lowlevel`: this process's environments and collector, then
    `vmpo.update` steps (or PPO minibatch steps, ``algorithm`` ppo) through the shared loop
    (with exact resume of the environments). Returns the learner, the loop's result and the
    evaluation it validated with."""
    if data.latents is None and config.policy != "comic":
        raise UsageError("the vmpo-latent policy needs reference latents")
    torch.manual_seed(config.seed)
    learner, layout = build_learner(config)
    env = TrackingEnv(data.clips, config.batch_size, config.env_config(), latents=data.latents,
                      seed=stream_seed(config.seed, ENV_STREAM, ctx.rank))
    evaluate = LowLevelEvaluation(config, data, layout, ctx.device)
    validate = evaluate if config.eval_every else None
    if isinstance(learner, TrackingPPOLearner):
        if run.latest_checkpoint() is None:  # a fresh run: pretrain
            if config.bc_steps:
                pretrain_on_references(learner, env, layout, config.bc_steps, config.bc_lead,
                                       stream_seed(config.seed, BC_STREAM, ctx.rank))
            if config.dagger.rounds:
                distil_teacher(config, data, learner, layout, run, ctx, evaluate)
        collector = TrackingPPOCollector(env, learner, layout, learner.config, config.seed,
                                         ctx.rank, ctx.device, config.assist_iterations)
        result = train_loop(learner, callable_batches(collector.sample), config, run, ctx,
                            provenance=data.provenance, validate=validate, state=collector,
                            log_extras=collector.log_extras)
        return learner, result, evaluate
    collector = RolloutCollector(env, learner, layout, config.vmpo.unroll, config.seed,
                                 ctx.rank, ctx.device)
    result = train_loop(
        learner, None, config, run, ctx, provenance=data.provenance,
        validate=validate, state=collector, log_extras=collector.log_extras,
        update=lambda step, optimizer_step: update(learner, collector.collect, optimizer_step,
                                                   step))
    return learner, result, evaluate
