"""The imitation phase (`camrl_jax.imitation`, `DEMOS=dir`): behaviour cloning against a loop
over tasks with optax's Adam, what it leaves alone, the demonstration files' errors, and a run
that records it as epoch -1 with the demonstrations in its buffer instead of a random prefill."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import TINY_SAC, FakeTaskEnv, assert_bitwise_equal, task, tiny_train_config

from camrl_jax import replay as rb
from camrl_jax.baselines.distral import DistralState
from camrl_jax.config import ConfigError, TrainConfig, validate
from camrl_jax.imitation import (
    LOSS_STATES,
    check_demos,
    load_demos,
    make_imitation,
    split_floats,
    with_view,
)
from camrl_jax.sac import make_sac, sac_agent
from camrl_jax.train import check_multi_process, train

OBS, ACT, T = 5, 2, 3


def demo_arrays(n: int, seed: int) -> dict:
    """`n` transitions of `make demos`' layout whose actions are a fixed function of the states."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    return dict(
        obs=obs,
        action=np.tanh(0.5 * obs[:, :ACT]).astype(np.float32),
        reward=np.ones(n, np.float32),
        next_obs=np.roll(obs, 1, axis=0),
        terminated=np.arange(n) == n - 1,
        truncated=np.zeros(n, bool),
        episode=np.zeros(n, np.int64),
    )


def write_demos(folder, names, sizes=(6, 9, 12)) -> None:
    folder.mkdir(exist_ok=True)
    for t, (name, n) in enumerate(zip(names, sizes)):
        np.savez(folder / f"{name}.npz", **demo_arrays(n, t))


def demo_replay(sizes=(6, 9, 12), capacity=16) -> rb.ReplayState:
    """A buffer holding only each task's demonstrations (as after the phase's insert)."""
    columns = {
        k: np.zeros((T, capacity, *v.shape[1:]), np.float32) for k, v in demo_arrays(1, 0).items()
    }
    for t, n in enumerate(sizes):
        for k, v in demo_arrays(n, t).items():
            columns[k][t, :n] = v
    data = rb.Transition(
        *(jnp.asarray(columns[k]) for k in ("obs", "action", "reward", "next_obs", "terminated"))
    )
    size = jnp.asarray(sizes, jnp.int32)
    return rb.ReplayState(data=data, pointer=size % capacity, size=size)


SAC = make_sac(TINY_SAC, OBS, ACT)
AGENT = sac_agent(SAC)


def drawn_state():
    """T tasks' SAC state, its float leaves drawn from numpy (a real `init` runs its random
    initialisers op by op under JAX_DISABLE_JIT)."""
    shapes = jax.eval_shape(lambda key: AGENT.init(key, T), jax.random.key(0))
    rng = np.random.default_rng(0)

    def draw(s):
        if jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.asarray(0.3 * rng.normal(size=s.shape).astype(s.dtype))
        return jnp.ones(s.shape, s.dtype)

    return jax.tree.map(draw, shapes)


def test_behaviour_cloning_equals_adam_on_each_tasks_own_loss():
    """Two steps of the phase equal, task by task, optax's Adam on that task's own squared
    error of `tanh(mean)` on the same batches; nothing but the actors moves. (Op by op only:
    the runs below and in test_resume.py imitate jitted.)"""
    state = drawn_state()
    replay, key, steps, lr = demo_replay(), jax.random.key(1), 2, 1e-2
    new, before, after = make_imitation(AGENT, 8, steps, lr)(state, replay, key)
    k_loss, k_steps = jax.random.split(key)
    fixed = rb.sample(replay, jax.random.split(k_loss, T), LOSS_STATES)
    batches = [
        rb.sample(replay, jax.random.split(k, T), 8) for k in jax.random.split(k_steps, steps)
    ]
    tx = optax.adam(lr)
    for t in range(T):

        def loss(params, batch, t=t):
            action = SAC.act_deterministic(params, batch.obs[t])
            return jnp.mean(jnp.square(action - batch.action[t]))

        params = task(state.actor_params, t)
        np.testing.assert_allclose(before[t], loss(params, fixed), rtol=1e-6)
        opt_state = tx.init(params)
        for batch in batches:
            updates, opt_state = tx.update(jax.grad(loss)(params, batch), opt_state, params)
            params = optax.apply_updates(params, updates)
        for got, want in zip(jax.tree.leaves(task(new.actor_params, t)), jax.tree.leaves(params)):
            np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-7)
        np.testing.assert_allclose(after[t], loss(params, fixed), rtol=1e-5)
    untouched = new.replace(actor_params=state.actor_params)
    assert_bitwise_equal(jax.device_get(untouched), jax.device_get(state))


def test_split_floats_keeps_the_other_leaves_and_with_view_merges_nested_views():
    tree = {"w": jnp.ones(2), "mask": jnp.array([True, False]), "n": jnp.int32(3)}
    floats, rebuild = split_floats(tree)
    assert len(floats) == 1
    back = rebuild([jnp.zeros(2)])
    assert back["mask"].dtype == bool and int(back["n"]) == 3 and float(back["w"].sum()) == 0
    # Distral's acting view: the task states' policy fields, the shared policy None
    state = DistralState(drawn_state(), distilled="pi0")
    view = DistralState(state.tasks.replace(critic_params=None, actor_params="new"), None)
    merged = with_view(state, view)
    assert merged.distilled == "pi0" and merged.tasks.actor_params == "new"
    assert merged.tasks.critic_params is state.tasks.critic_params


def test_missing_unreadable_or_mismatched_demonstrations_are_refused_in_one_line(tmp_path):
    names = ("a", "b", "c")
    with pytest.raises(ConfigError, match=r"demos folder .*nowhere.* does not exist; `make demos"):
        check_demos(str(tmp_path / "nowhere"), names)
    write_demos(tmp_path / "d", names[:2])
    with pytest.raises(ConfigError, match=r"no demonstrations of c \(no c\.npz\)") as e:
        load_demos(str(tmp_path / "d"), names, OBS, ACT)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match=r"do not fit task 'a' \(observations of 7"):
        load_demos(str(tmp_path / "d"), names[:2], 7, ACT)
    (tmp_path / "d" / "c.npz").write_bytes(b"not an npz")
    with pytest.raises(ConfigError, match=r"cannot read the demonstrations .*c\.npz"):
        load_demos(str(tmp_path / "d"), names, OBS, ACT)
    demos = load_demos(str(tmp_path / "d"), names[:2], OBS, ACT)
    assert [len(d.reward) for d in demos] == [6, 9]
    assert demos[0].terminal.dtype == np.float32 and demos[0].terminal[-1] == 1.0


def test_demos_settings_are_validated():
    with pytest.raises(ConfigError, match="ALGO=ac has none"):
        validate(TrainConfig(algo="ac", demos="d"))
    with pytest.raises(ConfigError, match="imitation_steps=0"):
        validate(TrainConfig(imitation_steps=0))
    with pytest.raises(ConfigError, match="imitation_lr"):
        validate(TrainConfig(imitation_lr=-1.0))
    with pytest.raises(ConfigError, match="runs in one process"):
        check_multi_process(TrainConfig(tasks="mt10", algo="sac", demos="d"))


def test_a_run_with_demos_records_the_imitation_phase_instead_of_a_prefill(tmp_path):
    env = FakeTaskEnv()
    write_demos(tmp_path / "demos", env.task_names)
    cfg = tiny_train_config(
        out=str(tmp_path / "run"), demos=str(tmp_path / "demos"), imitation_steps=30
    )
    with jax.disable_jit(False):
        run_dir = train(cfg.replace(sac=TINY_SAC), env)
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [-1, 0, 1]
    first = records[0]
    assert first["mode"] == "imitation" and first["env_steps"] == 0
    assert first["demo_transitions"] == [6, 9, 12] and first["imitation_steps"] == 30
    assert all(a < b for a, b in zip(first["imitation_loss"], first["imitation_loss_before"]))
    assert len(first["eval_return"]) == T and first["eval_episodes"] == cfg.eval_episodes
    # no random prefill: the first epoch's env steps are the training ones alone
    assert records[1]["env_steps"] == cfg.steps_per_epoch
    config = json.loads((run_dir / "config.json").read_text())
    assert (run_dir / "results.md").read_text().startswith("# Results after epoch 2 (16 env")
    assert config["config"]["demos"] == str(tmp_path / "demos")
    assert config["replay_capacity_per_task"] == 12 + cfg.epochs * cfg.steps_per_epoch


def test_a_replay_capacity_below_the_demonstrations_is_refused(tmp_path):
    env = FakeTaskEnv()
    write_demos(tmp_path / "demos", env.task_names)
    cfg = tiny_train_config(out=str(tmp_path / "run"), demos=str(tmp_path / "demos"))
    with pytest.raises(ConfigError, match="fewer than the 12 demonstration transitions of fake-2"):
        train(cfg.replace(replay_capacity=10), env)


def test_discrete_actions_are_refused(tmp_path):
    env = FakeTaskEnv()
    env.discrete = True
    write_demos(tmp_path / "demos", env.task_names)
    cfg = tiny_train_config(out=str(tmp_path / "run"), demos=str(tmp_path / "demos"))
    with pytest.raises(ConfigError, match="clones continuous actions"):
        train(cfg, env)
