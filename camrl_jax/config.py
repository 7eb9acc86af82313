"""Frozen configuration dataclasses and their validation.

Every field a user can set is documented here; `validate` turns a bad value into a
`ConfigError` that names the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

# Algorithms (`ALGO=`): CAMRL, the paper's baselines (camrl_jax.baselines), independent SAC.
ALGOS = ("camrl", "sac", "ac", "mtsac", "mhsac", "pcgrad", "distral", "softmodule", "yolor")
ENV_STRATEGIES = ("async", "sync")
INITS = ("shared", "independent")  # `TrainConfig.init`
TRANSFER_SPACES = ("weights", "policy")  # `CAMRLConfig.transfer_space`
FW_STEPS = ("classic", "warm")  # `CAMRLConfig.fw_step` (camrl_jax.camrl.frank_wolfe)
# Training curricula of a suite's tasks: "" = the suite's default (MiniGrid: mrcl, else none).
CURRICULA = ("", "mrcl", "none")
# The replay buffer may use at most this much memory by default (all tasks together).
DEFAULT_REPLAY_BUDGET_BYTES = 2 * 1024**3
MAX_REPLAY_PER_TASK = 1_000_000
# Config fields a resumed run may change (the rest must equal the checkpoint's).
RESUMABLE_FIELDS = ("epochs", "out", "progress", "ckpt_every", "devices")


class ConfigError(ValueError):
    """A configuration value a user chose is invalid; the message names it and the choices."""


@dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic of one task (SPEC section 1); identical for every task."""

    hidden: tuple[int, ...] = (128, 64, 32, 16)  # hidden layer sizes (NET=paper: the appendix's)
    lr: float = 3e-4  # Adam, for actor, critic and temperature
    gamma: float = 0.99  # discount
    tau: float = 0.005  # Polyak rate of the target critics
    batch_size: int = 128  # transitions per task per update
    init_log_alpha: float = 0.0  # initial log temperature
    target_entropy_scale: float = 1.0  # target entropy = -scale * |A|
    log_std_min: float = -20.0  # lower clip of the actor's log standard deviation
    log_std_max: float = 2.0  # upper clip of the actor's log standard deviation
    max_grad_norm: float = 0.0  # global-norm clipping of each network's gradient (0 = off)
    adam_eps: float = 1e-8  # Adam's epsilon


@dataclass(frozen=True)
class ACConfig:
    """`ALGO=ac`, the paper's "Single AC": n-step advantage actor-critic per task (on-policy).

    The networks are SAC's (`SACConfig.hidden`, the paper's architecture) with a state-value
    critic; `SACConfig.gamma` is the discount."""

    lr: float = 7e-4  # Adam, actor and critic
    n_steps: int = 5  # rollout length per task between two updates
    entropy_coef: float = 0.01  # weight of the policy's entropy bonus
    value_coef: float = 0.5  # weight of the value loss
    max_grad_norm: float = 0.5  # global-norm gradient clipping (0 = off)


@dataclass(frozen=True)
class DistralConfig:
    """`ALGO=distral` (Teh et al. 2017) in its SAC form: the regularised reward is
    `r + (alpha / beta) log pi_0(a|s) - (1 / beta) log pi_i(a|s)`."""

    alpha: float = 0.5  # weight alpha of log pi_0 in the reward (the paper's implementation)
    inv_beta: float = 1e-3  # 1/beta, the entropy cost (the grid's centre)
    lr: float = 4e-4  # epsilon, the initial learning rate (the grid's centre)


# The paper's Distral grid: (1/beta, epsilon) in {3e-4, 1e-3, 3e-3} x {2e-4, 4e-4, 8e-4}.
DISTRAL_GRID = tuple((b, e) for b in (3e-4, 1e-3, 3e-3) for e in (2e-4, 4e-4, 8e-4))


@dataclass(frozen=True)
class CAMRLConfig:
    """CAMRL's own hyper-parameters (SPEC sections 2-7); the defaults are the paper's."""

    warmup_epochs: int = 10  # N: parallel-mode epochs before the mode is drawn
    a: float = 1000.0  # I_mul term (i) = exp(-n / a); inf switches it off
    b: float = 1 / 40  # I_mul term (ii) = exp(-b L_nor); inf switches it off
    c: float = 2.0  # I_mul term (iii) interval half-width in stds; 0 switches it off
    d: float = 200.0  # steepness of the soft rank; 0 makes every rank constant
    mu1: float = 0.01  # sparsity weight of ||b_t||_1 in term0 and Omega_t
    mu2: float = 0.01  # weight of -b . l_t in term0
    # l1-ball radius of each row b_t of B, what task t passes to all the others together (the
    # paper: < 1/2); a column, what the others pass to t (Eq. 3), sums to at most (T-1) radius
    radius: float = 0.05
    kappa: float = 0.01  # weight of Omega_t in the curriculum actor loss (SPEC section 6)
    omega_through_adam: bool = False  # Omega's parameter terms in the loss Adam sees (literal form)
    fw_iters: int = 10  # Frank-Wolfe iterations per position
    # Frank-Wolfe step: classic gamma_k = 2/(k+2) (SPEC section 5: the first step jumps to a
    # vertex whatever the warm start) or warm, 2/(k+3) (the warm start keeps a third)
    fw_step: str = "classic"
    weights: str = "kendall"  # lambda_k: 'kendall' (uncertainty) or 'fixed' (the fallback)
    zero_lambdas: tuple[int, ...] = ()  # ablations: these lambda_k are forced to 0
    always_curriculum: bool = False  # no mode switch: every post-warm-up epoch is curriculum
    similarity: str = "critic_cosine"  # sim(j, t) of term4: critic_cosine, actor_cosine, embedding
    prior: str = ""  # '' (none) or mt10 (camrl_jax/camrl/priors/): adds the prior ranking term5
    mutual_pairs: int = 3  # random task pairs mutually evaluated at the end of each epoch
    mutual_episodes: int = 1  # episodes per direction of a pair
    mutual_horizon: int = 200  # step cap of a mutual-evaluation episode
    embedding_states: int = 100  # replay states for the embedding similarity
    # Transfer options beyond the paper (SPEC section 6; README, Options). transfer_ratio > 0
    # holds the decoupled parameter-space step at this multiple of the norm of the same
    # update's policy-loss gradient (0: the paper's kappa * lambda1, whatever it comes to)
    transfer_ratio: float = 0.0
    # where Eq. 3's pull and Eq. 15's basis term are measured: 'weights' (the paper: the
    # flattened actors) or 'policy' (the actors' pre-squashing mean actions on replay states)
    transfer_space: str = "weights"


# Ablations of SPEC section 10 (and the paper's ablation table), as changes to CAMRLConfig.
PRESETS: dict[str, dict] = {
    "default": {},
    "paper": {},  # the paper's hyper-parameters (the defaults); see PAPER_PROTOCOL
    "no_mode_switch": {"always_curriculum": True},
    "amrl": {"always_curriculum": True, "zero_lambdas": (2, 3, 4)},
    "a_inf": {"a": math.inf},
    "b_inf": {"b": math.inf},
    "c0": {"c": 0.0},
    "d0": {"d": 0.0},
    "lambda2_0": {"zero_lambdas": (2,)},
    "lambda3_0": {"zero_lambdas": (3,)},
    "lambda4_0": {"zero_lambdas": (4,)},
    # Beyond the paper: rows of B in the l1-ball of radius 1, and kappa set so that Omega's
    # parameter-space gradient equals the policy gradient in norm at the first curriculum
    # position (measured on mt3, seed 0: omega_pull_ratio 0.0041 there at kappa=0.01, so
    # kappa = 0.01 / 0.0041). The radius bounds a row b_t, what task t passes to all the others
    # together; Eq. 3's target sum_{j in P} B_jt w_j sums a column, each entry at most the
    # radius, so its weights total at most |P| radius <= (T-1) radius: at 0.05, 0.1 on mt3, far
    # from a mixture of other tasks' actors (weights summing to 1); at radius 1 it can be one.
    "transfer": {"radius": 1.0, "kappa": 2.5},
}


# Network presets (`NET=`): `SACConfig.hidden` of every actor and critic. paper: the paper's
# appendix; metaworld: the size Meta-World+ gives its shared-network baselines.
NETS: dict[str, tuple[int, ...]] = {"paper": (128, 64, 32, 16), "metaworld": (400, 400, 400)}


# A suite's own defaults of the run settings, where TrainConfig's (sized to Meta-World: K = 500
# steps an epoch, 5000 random prefill steps) would not fit it. Ravens: a step is one
# pick-and-place, 4 ms (insertion) to 0.6 s (sweeping) of CPU, and an episode 3 to 30 steps, so
# an epoch of about one episode (RAVENS.md 4.5), updates every 10 steps and 300 random
# prefill steps (500 and 5000 would take sweeping 5 and 50 minutes).
SUITE_DEFAULTS: dict[str, dict] = {
    "ravens": {"steps_per_epoch": 30, "update_every": 10, "prefill": 300},
}

# PRESET=paper: the paper's protocol on top of its hyper-parameters (experiments/run.py).
PAPER_PROTOCOL = {"epochs": 10_000, "seeds": 5}


def preset(name: str, **changes) -> CAMRLConfig:
    """The CAMRLConfig of ablation preset `name`, with further `changes` on top."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; valid choices: {', '.join(PRESETS)}")
    return CAMRLConfig(**{**PRESETS[name], **changes})


@dataclass(frozen=True)
class TrainConfig:
    """One training run: suite, algorithm, budget, evaluation and output."""

    # mt10 mt50 mt3 mt1 minigrid9 cheetah-vel ant-dir atari10 ravens10, or a,b,c task names
    tasks: str = "mt10"
    algo: str = "camrl"  # camrl sac ac mtsac mhsac pcgrad distral softmodule yolor
    # per-task networks (sac, camrl, distral's task policies, ac): 'shared', every task's from
    # one draw (SPEC section 1), or 'independent', each task's from a draw of its own
    init: str = "shared"
    epochs: int = 150  # each epoch = `steps_per_epoch` env steps per task
    steps_per_epoch: int = 500  # K; one Meta-World episode
    prefill: int = 5000  # random-action steps per task before the first epoch (not with demos)
    # imitation phase (`camrl_jax.imitation`): a folder of `make demos` ('' = none); its
    # demonstrations fill the replay buffer instead of the random prefill, then
    # `imitation_steps` Adam steps of behaviour cloning at `imitation_lr` train each actor
    demos: str = ""
    imitation_steps: int = 2000
    imitation_lr: float = 1e-3
    updates_per_step: int = 1  # gradient updates per env step per task (update-to-data ratio)
    update_every: int = 50  # env steps between two jitted update calls (G = this * UTD)
    replay_capacity: int = 0  # transitions per task; 0 = auto (see `replay_capacity_for`)
    eval_every: int = 10  # evaluate every this many epochs (and after the last)
    eval_episodes: int = 10  # deterministic evaluation episodes per task (SPEC section 12)
    final_eval_episodes: int = 50  # the same, in the evaluation after the last epoch
    seed: int = 0  # seeds networks, sampling and the environments (goals, resets)
    envs: str = "async"  # async (a worker process per task) or sync (in-process)
    curriculum: str = ""  # MiniGrid: mrcl (mastering-rate teacher) or none; '' = suite's
    on_device: bool = True  # Brax: run each epoch on device (False: step it from Python)
    # task-axis devices; must divide T; 0 = the most available that divide T (on a CPU, one
    # process: 1 for the shared-network algorithms, whose all-reduce costs more than it gains)
    devices: int = 0
    overlap: bool = True  # act with the previous update's parameters while the next one runs
    # run directory; "" = runs/<tasks>-<algo>-seed<seed>-<timestamp> (several seeds: the seed
    # group, runs/<tasks>-<algo>-<timestamp>/seed<s>/); a run or a seed group alone resumes it
    out: str = ""
    # checkpoint after the first epoch, every this many epochs and after the last (0: at the
    # first epoch end 10 minutes or more after the last checkpoint)
    ckpt_every: int = 0
    progress: bool = True  # show a progress bar
    sac: SACConfig = field(default_factory=SACConfig)
    camrl: CAMRLConfig = field(default_factory=CAMRLConfig)
    ac: ACConfig = field(default_factory=ACConfig)
    distral: DistralConfig = field(default_factory=DistralConfig)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


def _positive(name: str, value, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"invalid {name}={value!r}; it must be a finite number {bound}")


def validate(cfg: TrainConfig, task_set_names=()) -> TrainConfig:
    """Check every field; return `cfg` unchanged or raise `ConfigError` naming the bad value."""
    from camrl_jax.envs.registry import UnknownTaskSetError, get_task_set  # pure data

    try:
        suite = get_task_set(cfg.tasks).suite
    except UnknownTaskSetError as e:
        if task_set_names:  # callers that build environments pass the registered names
            raise ConfigError(str(e)) from None
        suite = ""
    if cfg.algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {cfg.algo!r}; valid choices: {', '.join(ALGOS)}")
    if cfg.envs not in ENV_STRATEGIES:
        raise ConfigError(
            f"unknown env strategy {cfg.envs!r}; valid choices: {', '.join(ENV_STRATEGIES)}"
        )
    _choice("curriculum", cfg.curriculum, CURRICULA)
    _choice("init", cfg.init, INITS)
    if cfg.curriculum == "mrcl" and suite != "minigrid":
        raise ConfigError(
            f"curriculum 'mrcl' is MiniGrid's mastering-rate teacher; task set {cfg.tasks!r} "
            "takes curriculum 'none' (or leave it empty)"
        )
    for name in ("epochs", "steps_per_epoch", "updates_per_step", "update_every", "eval_every"):
        _positive(name, getattr(cfg, name))
        if not isinstance(getattr(cfg, name), int):
            raise ConfigError(f"invalid {name}={getattr(cfg, name)!r}; it must be an integer")
    for name in ("prefill", "replay_capacity", "seed", "ckpt_every"):
        _positive(name, getattr(cfg, name), allow_zero=True)
    _validate_imitation(cfg)
    for name in ("eval_episodes", "final_eval_episodes"):  # a run must measure something
        if not isinstance(getattr(cfg, name), int) or getattr(cfg, name) < 1:
            raise ConfigError(
                f"invalid {name}={getattr(cfg, name)!r}; it must be a positive integer "
                "(every run evaluates; SPEC section 12)"
            )
    if not isinstance(cfg.devices, int) or cfg.devices < 0:
        raise ConfigError(
            f"invalid devices={cfg.devices!r}; it must be 0 (all) or a positive integer"
        )
    s = cfg.sac
    for name in ("lr", "tau", "batch_size", "target_entropy_scale"):
        _positive(f"sac.{name}", getattr(s, name))
    _positive("sac.max_grad_norm", s.max_grad_norm, allow_zero=True)
    _positive("sac.adam_eps", s.adam_eps)
    if not 0.0 <= s.gamma < 1.0:
        raise ConfigError(f"invalid sac.gamma={s.gamma!r}; it must lie in [0, 1)")
    if not 0.0 < s.tau <= 1.0:
        raise ConfigError(f"invalid sac.tau={s.tau!r}; it must lie in (0, 1]")
    if not s.hidden or any(not isinstance(h, int) or h <= 0 for h in s.hidden):
        raise ConfigError(f"invalid sac.hidden={s.hidden!r}; it must be positive integers")
    if cfg.steps_per_epoch % cfg.update_every:
        raise ConfigError(
            f"invalid update_every={cfg.update_every}; it must divide "
            f"steps_per_epoch={cfg.steps_per_epoch}"
        )
    _validate_camrl(cfg.camrl)
    for name in ("lr", "n_steps"):
        _positive(f"ac.{name}", getattr(cfg.ac, name))
    for name in ("entropy_coef", "value_coef", "max_grad_norm"):
        _positive(f"ac.{name}", getattr(cfg.ac, name), allow_zero=True)
    if not isinstance(cfg.ac.n_steps, int):
        raise ConfigError(f"invalid ac.n_steps={cfg.ac.n_steps!r}; it must be an integer")
    if cfg.algo == "ac" and cfg.update_every % cfg.ac.n_steps:
        raise ConfigError(
            f"invalid ac.n_steps={cfg.ac.n_steps}; it must divide update_every={cfg.update_every}"
        )
    for name in ("alpha", "inv_beta", "lr"):
        _positive(f"distral.{name}", getattr(cfg.distral, name))
    if cfg.prefill < s.batch_size:
        raise ConfigError(
            f"invalid prefill={cfg.prefill}; it must be at least the batch size {s.batch_size}"
        )
    return cfg


def _validate_imitation(cfg: TrainConfig) -> None:
    if not isinstance(cfg.demos, str):
        raise ConfigError(f"invalid demos={cfg.demos!r}; it must be a folder of `make demos`")
    if cfg.demos and cfg.algo == "ac":
        raise ConfigError(
            "demos: the imitation phase is for the replay algorithms (its demonstrations fill "
            "the replay buffer); ALGO=ac has none"
        )
    if not isinstance(cfg.imitation_steps, int) or cfg.imitation_steps < 1:
        raise ConfigError(
            f"invalid imitation_steps={cfg.imitation_steps!r}; it must be a positive integer"
        )
    _positive("imitation_lr", cfg.imitation_lr)


SIMILARITIES = ("critic_cosine", "actor_cosine", "embedding")
WEIGHTINGS = ("kendall", "fixed")
PRIORS = ("", "mt10")


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        shown = ", ".join(repr(c) if c == "" else c for c in choices)
        raise ConfigError(f"unknown {name} {value!r}; valid choices: {shown}")


def _validate_camrl(c: CAMRLConfig) -> None:
    for name in (
        "warmup_epochs",
        "fw_iters",
        "mutual_pairs",
        "mutual_episodes",
        "mutual_horizon",
        "embedding_states",
    ):
        value = getattr(c, name)
        if not isinstance(value, int) or value < (
            0 if name in ("warmup_epochs", "mutual_pairs") else 1
        ):
            raise ConfigError(f"invalid camrl.{name}={value!r}; it must be a positive integer")
    for name in ("a", "b"):  # inf is allowed: it switches the I_mul term off
        if not getattr(c, name) > 0:
            raise ConfigError(f"invalid camrl.{name}={getattr(c, name)!r}; it must be > 0 (or inf)")
    for name in ("c", "d", "mu1", "mu2", "kappa", "transfer_ratio"):
        _positive(f"camrl.{name}", getattr(c, name), allow_zero=True)
    _choice("camrl.transfer_space", c.transfer_space, TRANSFER_SPACES)
    _choice("camrl.fw_step", c.fw_step, FW_STEPS)
    if c.transfer_ratio and c.omega_through_adam:
        raise ConfigError(
            f"invalid camrl.transfer_ratio={c.transfer_ratio!r} with camrl.omega_through_adam: "
            "the ratio holds the decoupled step's strength; use one or the other"
        )
    if not (c.radius > 0.0 and math.isfinite(c.radius)):
        raise ConfigError(
            f"invalid camrl.radius={c.radius!r}; it must be a positive number (the paper's "
            "analysis takes it below 0.5, PRESET=transfer uses 1)"
        )
    _choice("camrl.weights", c.weights, WEIGHTINGS)
    _choice("camrl.similarity", c.similarity, SIMILARITIES)
    _choice("prior", c.prior, PRIORS)
    bad = [k for k in c.zero_lambdas if k not in range(6)]
    if bad:
        raise ConfigError(f"invalid camrl.zero_lambdas={c.zero_lambdas!r}; entries must be 0..5")


def replay_capacity_for(cfg: TrainConfig, num_tasks: int, bytes_per_transition: int) -> int:
    """Per-task replay capacity: the configured one, or the smallest of the run's total steps,
    1e6 (SPEC default) and what fits `DEFAULT_REPLAY_BUDGET_BYTES` over all tasks."""
    if cfg.replay_capacity:
        return cfg.replay_capacity
    run_steps = cfg.prefill + cfg.epochs * cfg.steps_per_epoch
    fits = DEFAULT_REPLAY_BUDGET_BYTES // (num_tasks * bytes_per_transition)
    return int(max(cfg.sac.batch_size, min(run_steps, MAX_REPLAY_PER_TASK, fits)))
