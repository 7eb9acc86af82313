"""The imitation phase (`DEMOS=dir`): demonstrations in the replay buffer, then behaviour cloning.

A run given `cfg.demos` (a folder of `make demos`: `<task>.npz` per task, `experiments/demos.py`)
starts, instead of the random prefill of SPEC section 2, with

1. every task's demonstration transitions in its replay buffer (`demo_transitions`);
2. `cfg.imitation_steps` Adam steps (learning rate `cfg.imitation_lr`) of behaviour cloning on
   each task's acting parameters (`Agent.acting_view`: the actor), each step on a fresh batch of
   `cfg.sac.batch_size` demonstration transitions per task drawn from that buffer, minimising

       L_BC = mean over the batch and the action's dimensions of (a_det(s) - a_demo)^2,

   `a_det` the agent's deterministic action (`tanh` of the actor's mean, the action evaluation
   takes) summed over the tasks (a per-task network gets only its own task's gradient);
3. an evaluation of the cloned policies, recorded as epoch -1 (`camrl_jax.train.imitation_phase`).

Continuous actions only: a discrete policy's deterministic action (an argmax) has no gradient.

The paper gives no details of its imitation phase. Decided here (README, Ravens): the squared
error of the deterministic action (the Gaussian log-likelihood at a fixed spread) leaves the
policy's standard deviation, and so SAC's exploration, to SAC; the critics learn from the
demonstrations in the buffer in the epochs that follow, as from any transition; the clone's
optimiser is its own, so SAC's Adam moments start from zero as without imitation. Its key is
its own (`IMITATION_STREAM`): no other random stream moves.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from camrl_jax import replay as rb
from camrl_jax.agent import Agent
from camrl_jax.config import ConfigError
from camrl_jax.optim import gradient_step

IMITATION_STREAM = 2**31 - 3  # `fold_in(update_key, ...)` of the imitation phase's key
LOSS_STATES = 1024  # demonstration transitions per task on which the recorded loss is measured
DEMO_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


def demo_file(folder: str | Path, task: str) -> Path:
    return Path(folder) / f"{task}.npz"


def check_demos(folder: str, task_names) -> None:
    """ConfigError unless `folder` holds a demonstration file of every one of `task_names`."""
    path = Path(folder)
    hint = f"`make demos TASKS=<tasks> DEMOS=<n> OUT={folder}` writes them"
    if not path.is_dir():
        raise ConfigError(f"demos folder {folder!r} does not exist; {hint}")
    missing = [t for t in task_names if not demo_file(path, t).is_file()]
    if missing:
        raise ConfigError(
            f"demos folder {folder!r} has no demonstrations of {', '.join(missing)} "
            f"(no {demo_file(path, missing[0]).name}); {hint}"
        )


def load_demos(folder: str, task_names, obs_dim: int, act_dim: int) -> list[rb.Transition]:
    """Each task's demonstrations as host arrays `[n_t, ...]` of the replay buffer's layout
    (`terminal` from `terminated`: a time limit bootstraps, as in training); ConfigError naming
    the file for a missing, unreadable, empty or mismatched one."""
    check_demos(folder, task_names)
    demos = []
    for task in task_names:
        path = demo_file(folder, task)
        try:
            with np.load(path) as f:
                arrays = {name: np.asarray(f[name]) for name in DEMO_FIELDS}
        except (OSError, ValueError, KeyError) as e:
            raise ConfigError(
                f"cannot read the demonstrations {path} ({e}); it must be an .npz of "
                f"`make demos` with the arrays {', '.join(DEMO_FIELDS)}"
            ) from None
        n = len(arrays["reward"])
        shapes = {"obs": (n, obs_dim), "next_obs": (n, obs_dim), "action": (n, act_dim)}
        bad = {k: arrays[k].shape for k, shape in shapes.items() if arrays[k].shape != shape}
        if n == 0 or bad:
            raise ConfigError(
                f"the demonstrations {path} do not fit task {task!r} (observations of {obs_dim}, "
                f"actions of {act_dim} numbers): {'no transitions' if n == 0 else bad}"
            )
        f32 = np.float32
        demos.append(
            rb.Transition(
                arrays["obs"].astype(f32), arrays["action"].astype(f32),
                arrays["reward"].astype(f32), arrays["next_obs"].astype(f32),
                arrays["terminated"].astype(f32),
            )
        )  # fmt: skip
    return demos


def env_demos(folder: str, env, task_names) -> list[rb.Transition]:
    """`load_demos` of `task_names` at the sizes of `env` (a `TaskEnv`); ConfigError for a
    suite of discrete actions (module docstring)."""
    if env.discrete:
        raise ConfigError(
            "demos: the imitation phase clones continuous actions; these tasks have discrete ones"
        )
    return load_demos(folder, task_names, env.obs_dim, env.act_dim)


def check_capacity(demos: list[rb.Transition], task_names, capacity: int) -> None:
    """ConfigError unless a replay buffer of `capacity` transitions per task holds every task's
    demonstrations."""
    for task, d in zip(task_names, demos):
        if len(d.reward) > capacity:
            raise ConfigError(
                f"the replay buffer holds {capacity} transitions per task, fewer than the "
                f"{len(d.reward)} demonstration transitions of {task}: raise replay_capacity"
            )


def split_floats(tree):
    """`(floats, rebuild)`: the floating-point leaves of `tree` and `rebuild(floats) -> tree`
    with them put back (the other leaves, such as an action mask, kept)."""
    leaves, treedef = jax.tree.flatten(tree)
    is_float = [jnp.issubdtype(jnp.result_type(x), jnp.floating) for x in leaves]

    def rebuild(floats):
        it = iter(floats)
        return treedef.unflatten([next(it) if f else x for x, f in zip(leaves, is_float)])

    return [x for x, f in zip(leaves, is_float) if f], rebuild


def with_view(state, view):
    """`state` with what `view` (an `acting_view` of it) holds put in: each field of `view` that
    is not None replaces `state`'s, a nested state field by the same rule."""
    if not dataclasses.is_dataclass(view):
        return view
    changes = {}
    for f in dataclasses.fields(view):
        value = getattr(view, f.name)
        if value is not None:
            changes[f.name] = with_view(getattr(state, f.name), value)
    return state.replace(**changes)


def bc_losses(agent: Agent, state, obs: jax.Array, action: jax.Array) -> jax.Array:
    """`[T]`: L_BC of each task (module docstring) at `obs [T, B, o]`, `action [T, B, A]`."""
    act = jax.vmap(lambda o: agent.act_deterministic(state, o), in_axes=1, out_axes=1)
    return jnp.mean(jnp.square(act(obs) - action), axis=(1, 2))


def make_imitation(agent: Agent, batch_size: int, steps: int, lr: float):
    """The pure `imitate(state, replay, key) -> (state, loss_before [T], loss_after [T])`: `steps`
    behaviour-cloning steps in one `lax.scan` on the float leaves of `agent.acting_view(state)`,
    batches from `replay` (which holds the demonstrations); the losses on one fixed sample of
    `LOSS_STATES` transitions per task before and after."""
    tx = optax.adam(lr)

    def imitate(state, replay: rb.ReplayState, key: jax.Array):
        num_tasks = replay.size.shape[0]
        k_loss, k_steps = jax.random.split(key)
        fixed = rb.sample(replay, jax.random.split(k_loss, num_tasks), LOSS_STATES)
        params, rebuild = split_floats(agent.acting_view(state))

        def loss(p, batch):
            return bc_losses(agent, rebuild(p), batch.obs, batch.action)

        def step(carry, k):
            p, opt_state = carry
            batch = rb.sample(replay, jax.random.split(k, num_tasks), batch_size)
            p, opt_state, _ = gradient_step(tx, lambda q: jnp.sum(loss(q, batch)), p, opt_state)
            return (p, opt_state), None

        before = loss(params, fixed)
        (params, _), _ = jax.lax.scan(
            step, (params, tx.init(params)), jax.random.split(k_steps, steps)
        )
        return with_view(state, rebuild(params)), before, loss(params, fixed)

    return imitate
