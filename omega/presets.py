"""Presets: a whole study's configuration as one typed value, registered by name.

A :class:`Preset` is the training env (:class:`EnvConfig`), the training loop
(:class:`TrainConfig`), the evaluation (:class:`EvalConfig`), the runs (variants x seeds) and the
training stages: from a fraction of the run on, settings that change inside the same run (same
networks, same optimiser, same env states), e.g. a reward-weight step or smaller PPO steps late.

    from omega.presets import get_preset, customize
    preset = customize(get_preset("paper"), seeds=2, env=("rewards.weights.alive=1.0",))

A new preset is one entry of :data:`PRESETS`.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence, Tuple

from omega.agents.config import CurriculumConfig, PPOConfig, TrainConfig
from omega.agents.train import SCHEDULED_PPO_FIELDS, Schedule
from omega.agents.variants import VARIANTS
from omega.physics.config import (
    UNIT_METRIC_PREFIX,
    EnvConfig,
    PushConfig,
    RandomizationConfig,
    assign_fields,
    override,
)
from omega.physics.terrain import TerrainConfig
from omega.serialize import config_from_dict, config_to_dict

# The paper's terrains (flat ground, slopes, rough slopes, stairs); proportions chosen.
MIXED_TERRAIN = TerrainConfig(types=("flat", "slope", "rough_slope", "stairs"), proportions=(0.4, 0.2, 0.2, 0.2))

# Evaluation grid (chosen): the training ranges are v_x in [-0.3, 0.3] m/s, T in [0.36, 0.44] s;
# the cells outside them are out of distribution (OOD).
GRID_SPEEDS = (-0.5, -0.3, -0.15, 0.0, 0.15, 0.3, 0.5)
GRID_PERIODS = (0.32, 0.36, 0.40, 0.44, 0.48)

# Stage settings that leave the training state's structure alone (a stage may change these only).
STAGE_TRAIN_PREFIXES = ("ppo.", "estimator.")


@dataclasses.dataclass(frozen=True)
class Stage:
    """From ``start`` (fraction of the run's chunks, rounded to a chunk; 0 < start < 1) on, train
    with these ``EnvConfig`` (``env``) and ``TrainConfig`` (``train``, ``ppo.*``/``estimator.*``
    only) settings on top of the preset's and of every earlier stage's."""

    start: float
    env: Tuple[str, ...] = ()
    train: Tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The evaluation grid: ``episodes`` fixed-seed episodes of ``seconds`` [s] per (speed [m/s],
    period [s]) cell, on flat ground with no random pushes. With ``progress_every`` > 0, a cheap
    evaluation during training every that many chunks: one episode of ``progress_seconds`` per
    in-distribution cell of the grid on the nominal robot (learning curves of the criteria)."""

    episodes: int = 32
    seconds: float = 20.0  # paper: 20 s episodes
    speeds: Tuple[float, ...] = GRID_SPEEDS
    periods: Tuple[float, ...] = GRID_PERIODS
    progress_every: int = 0  # chunks; 0 = no evaluation during training
    progress_seconds: float = 10.0  # [s] chosen: long enough for 20+ hops at T = 0.44 s


@dataclasses.dataclass(frozen=True)
class StagePlan:
    """One stage as it trains: chunks ``first_chunk`` .. the next stage's first - 1."""

    first_chunk: int
    env: EnvConfig
    train: TrainConfig
    assignments: Tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Preset:
    """A study's whole configuration.

    Attributes:
      name: registry name (``"cpu"``, ``"paper"``), or the name it was derived from.
      env: the training env of the first stage.
      train: the training loop (envs per run, rollout length, iterations = num_chunks x
        iterations_per_chunk, networks, PPO).
      eval: the evaluation grid.
      seeds: seeds per variant.
      variants: names of omega.agents.variants.VARIANTS trained, each with every seed.
      stages: later training stages (see :class:`Stage`).
      reductions: what this preset reduces from the paper's setup, one phrase each (printed in
        the study's summary).
    """

    name: str
    env: EnvConfig
    train: TrainConfig
    eval: EvalConfig = EvalConfig()
    seeds: int = 5
    variants: Tuple[str, ...] = tuple(VARIANTS)
    stages: Tuple[Stage, ...] = ()
    reductions: Tuple[str, ...] = ()

    @property
    def iterations(self) -> int:
        return self.train.num_chunks * self.train.iterations_per_chunk

    def validate(self) -> "Preset":
        """Raise ValueError naming the bad setting; return self."""
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds must be an integer >= 1, got {self.seeds!r}")
        if not self.variants:
            raise ValueError("variants: at least one variant is needed")
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
        if len(set(self.variants)) != len(self.variants):
            raise ValueError(f"variants repeat: {list(self.variants)}")
        e = self.eval
        if isinstance(e.episodes, bool) or not isinstance(e.episodes, int) or e.episodes < 1 or not e.seconds > 0:
            raise ValueError(
                f"eval: episodes must be an integer >= 1 and seconds > 0, got {e.episodes!r}, {e.seconds!r}"
            )
        if not e.speeds or not e.periods or min(e.periods) <= 0:
            raise ValueError("eval: the grid needs speeds and positive periods")
        self.train.validate()
        stage_plan(self)
        return self


def stage_plan(preset: Preset) -> Tuple[StagePlan, ...]:
    """The preset's stages as they train: the first at chunk 0 with ``preset.env``/``preset.train``,
    each later one at ``round(start * num_chunks)`` with its settings added to the earlier ones'. A
    stage that rounds to chunk 0 or to the end is dropped (a short run has fewer stages). Raises
    ValueError for a setting a stage may not change (the critic's or the encoder's input size, a
    TrainConfig field outside ``ppo.*``/``estimator.*``) or a bad value."""
    n = preset.train.num_chunks
    plans = [StagePlan(0, preset.env, preset.train, ())]
    env_done: Tuple[str, ...] = ()
    train_done: Tuple[str, ...] = ()
    for stage in sorted(preset.stages, key=lambda s: s.start):
        if not 0.0 < stage.start < 1.0:
            raise ValueError(f"stage start {stage.start} must be a fraction of the run in (0, 1)")
        bad = [a for a in stage.train if not a.strip().startswith(STAGE_TRAIN_PREFIXES)]
        if bad:
            raise ValueError(
                f"stage at {stage.start}: {bad} would change the training state; a stage may set "
                f"only {', '.join(p + '*' for p in STAGE_TRAIN_PREFIXES)}"
            )
        env_done += tuple(stage.env)
        train_done += tuple(stage.train)
        env = override(preset.env, env_done)
        if env.history_len != preset.env.history_len or env.critic_vel_mean != preset.env.critic_vel_mean:
            raise ValueError(
                f"stage at {stage.start}: history_len and critic_vel_mean size the networks' inputs; "
                "set them for the whole run, not in a stage"
            )
        train = assign_fields(preset.train, train_done, "stage")
        train.validate()
        chunk = int(round(stage.start * n))
        if not 0 < chunk < n:
            continue
        if chunk == plans[-1].first_chunk:  # two stages on one chunk: the later settings win
            plans[-1] = StagePlan(chunk, env, train, plans[-1].assignments + tuple(stage.env) + tuple(stage.train))
        else:
            plans.append(StagePlan(chunk, env, train, tuple(stage.env) + tuple(stage.train)))
    return tuple(plans)


def program_schedule(plans: Sequence[StagePlan]) -> Optional[Schedule]:
    """The stages of ``plans`` as one training program's :class:`omega.agents.train.Schedule`:
    PPO coefficients (SCHEDULED_PPO_FIELDS) and reward weights by iteration on top of the first
    plan's configs; None for one stage, or where the stages differ in anything else (those train
    one program per stage)."""
    if len(plans) < 2:
        return None
    first = plans[0]
    weights = [dict(p.env.rewards.weights) for p in plans]

    def without_weights(env: EnvConfig) -> EnvConfig:
        return dataclasses.replace(env, rewards=dataclasses.replace(env.rewards, weights=()))

    def without_scheduled(train: TrainConfig) -> TrainConfig:
        return dataclasses.replace(
            train, ppo=dataclasses.replace(train.ppo, **dict.fromkeys(SCHEDULED_PPO_FIELDS, 0.0))
        )

    for plan, w in zip(plans[1:], weights[1:]):
        if without_weights(plan.env) != without_weights(first.env):
            return None
        if without_scheduled(plan.train) != without_scheduled(first.train):
            return None
        if set(w) != set(weights[0]):
            return None
    ppo = tuple(
        (f, tuple(float(getattr(p.train.ppo, f)) for p in plans))
        for f in SCHEDULED_PPO_FIELDS
        if len({getattr(p.train.ppo, f) for p in plans}) > 1
    )
    reward = []
    for n, w0 in weights[0].items():
        ws = tuple(float(w[n]) for w in weights)
        if len(set(ws)) > 1:  # HopperEnv's metric: the weighted term, or the unit one where weighted 0
            reward.append((n, tuple(w / w0 - 1.0 for w in ws)) if w0 != 0.0 else (UNIT_METRIC_PREFIX + n, ws))
    starts = tuple(p.first_chunk * first.train.iterations_per_chunk for p in plans)
    return Schedule(starts=starts, ppo=ppo, reward=tuple(reward)).validate()


def customize(
    preset: Preset,
    *,
    seeds: Optional[int] = None,
    envs: Optional[int] = None,
    chunks: Optional[int] = None,
    iterations_per_chunk: Optional[int] = None,
    variants: Optional[Sequence[str]] = None,
    env: Sequence[str] = (),
    train: Sequence[str] = (),
    stages: Optional[Sequence[Stage]] = None,
    eval_episodes: Optional[int] = None,
) -> Preset:
    """``preset`` with sizes and ``"dotted.name=value"`` settings changed and validated; a bad one
    is a ValueError naming it. ``env`` applies to the first stage (later stages keep their own
    changes on top), ``train`` to every stage; ``stages`` replaces the preset's stages."""
    for name, value in (
        ("seeds", seeds),
        ("envs", envs),
        ("chunks", chunks),
        ("iterations_per_chunk", iterations_per_chunk),
        ("eval_episodes", eval_episodes),
    ):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    tcfg = preset.train
    sizes = {
        k: v
        for k, v in (("num_envs", envs), ("num_chunks", chunks), ("iterations_per_chunk", iterations_per_chunk))
        if v is not None
    }
    tcfg = dataclasses.replace(tcfg, **sizes)
    tcfg = assign_fields(tcfg, train, "--train")
    out = dataclasses.replace(
        preset,
        env=override(preset.env, env),
        train=tcfg,
        seeds=preset.seeds if seeds is None else seeds,
        variants=preset.variants if variants is None else tuple(variants),
        stages=preset.stages if stages is None else tuple(stages),
        eval=preset.eval if eval_episodes is None else dataclasses.replace(preset.eval, episodes=eval_episodes),
    )
    return out.validate()


def preset_to_dict(preset: Preset) -> dict:
    """The preset as JSON-able settings (``run.json``, policy files)."""
    return config_to_dict(preset)


def preset_from_dict(data: dict) -> Preset:
    """:func:`preset_to_dict`'s output back as a :class:`Preset`."""
    return config_from_dict(Preset, data, "preset")


# -- the registry ---------------------------------------------------------------------------------

# What the recipe of docs/results.md taught, in its order inside one run: the critic's input v̄ (the
# running mean velocity that tracking_mean_lin_vel scores) from the start; the off-schedule contact
# penalty x4 (chosen -2.0: puts the hop on the commanded period) from a quarter of the run, once
# the runs hop (docs/results.md, the preset from scratch); the tracking weights x3 once the hop is
# on the clock; finally smaller PPO steps.
_OFF_SCHEDULE_X4 = ("rewards.weights.off_schedule_contact=-2.0",)
_PAPER_ENV = EnvConfig(terrain=MIXED_TERRAIN, critic_vel_mean=True)
_PAPER_STAGES = (
    Stage(0.25, env=_OFF_SCHEDULE_X4),
    Stage(0.5, env=("rewards.weights.tracking_lin_vel=6.0", "rewards.weights.tracking_mean_lin_vel=6.0")),
    Stage(0.8, train=("ppo.desired_kl=0.005", "ppo.max_lr=0.001", "ppo.entropy_coef=0.003")),
)

PAPER = Preset(
    name="paper",
    env=_PAPER_ENV,
    # 4,096 envs x 24 steps x 800 iterations = 79 M env steps per run (chosen).
    train=TrainConfig(
        num_envs=4096,
        num_steps=24,
        iterations_per_chunk=50,
        num_chunks=16,
        ppo=PPOConfig(),
        # Chosen: the randomization starts at the modelled robot and widens by 1 % of its ranges
        # after each iteration in which 30 % of the ended episodes lasted the full 20 s.
        curriculum=CurriculumConfig(start=0.0, survival=0.3, step=0.01),
    ),
    eval=EvalConfig(progress_every=1),
    seeds=5,
    stages=_PAPER_STAGES,
)

# The CPU default: a first run on a 2-core machine in minutes. Each reduction is listed in the summary.
_CPU_ENV = dataclasses.replace(
    override(_PAPER_ENV, _OFF_SCHEDULE_X4),
    terrain=TerrainConfig(),
    planar=True,
    randomization=dataclasses.replace(RandomizationConfig.off(), friction=(0.8, 0.8)),
    push=PushConfig(random_interval_s=0.0),
)

CPU = Preset(
    name="cpu",
    env=_CPU_ENV,
    train=TrainConfig(num_envs=256, num_steps=24, iterations_per_chunk=10, num_chunks=6, ppo=PPOConfig()),
    eval=EvalConfig(episodes=4, seconds=20.0, speeds=(-0.3, 0.0, 0.3, 0.5), periods=(0.36, 0.40, 0.48)),
    seeds=1,
    stages=(),  # one training program: on a 2-core CPU each stage's compile costs minutes
    reductions=(
        "2D (planar base)",
        "flat ground",
        "no domain randomization, sensor noise or pushes",
        "256 envs x 60 iterations per run (the paper preset: 4,096 x 800)",
        "one training stage",
        "1 seed",
        "4 episodes per cell on a 4 x 3 grid",
    ),
)

PRESETS = {p.name: p for p in (CPU, PAPER)}


def get_preset(name: str) -> Preset:
    """The registered preset ``name``; ValueError listing the known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]
