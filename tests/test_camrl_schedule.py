"""CAMRL's schedule (`camrl_jax.camrl.schedule`, Algorithm 1) end to end on a fake suite: modes,
curriculum epochs, B, mutual evaluation, records."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import FakeTaskEnv, task, tiny_train_config

from camrl_jax.camrl.indicator import choose_mode
from camrl_jax.config import CAMRLConfig, preset
from camrl_jax.train import build_parts, run_parts, train


def camrl_config(**camrl_changes):
    """Epochs of K = 2 steps per task in one chunk, prefill of one batch, 2 Frank-Wolfe steps."""
    camrl = CAMRLConfig(**{"warmup_epochs": 1, "fw_iters": 2, **camrl_changes})
    return tiny_train_config(
        algo="camrl", camrl=camrl, steps_per_epoch=2, update_every=2, prefill=8
    )


class StepCounter(FakeTaskEnv):
    """Reports each epoch's training steps in the run's records (`epoch_metrics`): per task,
    and how many were full steps (every env at once). Evaluation steps are not counted."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.task_steps, self.full_steps = np.zeros(self.num_tasks, int), 0

    def step(self, actions):
        if not self.evaluating:
            self.task_steps, self.full_steps = self.task_steps + 1, self.full_steps + 1
        return super().step(actions)

    def step_task(self, t, action):
        if not self.evaluating:
            self.task_steps[t] += 1
        return super().step_task(t, action)

    def epoch_metrics(self):
        counts = {"task_steps": self.task_steps.tolist(), "full_steps": self.full_steps}
        self.task_steps, self.full_steps = np.zeros(self.num_tasks, int), 0
        return counts


def deterministic_return(parts, env, policy, target):
    """Task `policy`'s deterministic policy on task `target` of the fake `env` for one episode
    from its start state, stepped here by hand: what mutual evaluation records as `p_ij`."""
    params = task(parts.learner.state.actor_params, policy)
    mask = parts.learner.state.action_mask[target]
    obs, total = env.reset_task(target), 0.0
    for step in range(env.max_episode_steps):
        action = np.asarray(parts.schedule.sac.act_deterministic(params, obs, mask))
        result = env.step_task(target, action)
        total, obs = total + float(result.reward), result.obs
        assert bool(result.truncated) == (step == env.max_episode_steps - 1)
    return total


def test_end_to_end_modes_indicator_mutual_evaluation_and_a_feasible_b(tmp_path):
    """Three epochs, seed 0: the warm-up epoch, then the mode drawn from `u < I_mul` (SPEC
    sections 2, 3): seed 0's first two draws give a parallel and then a curriculum epoch. With
    the embedding similarity (the critic cosine: the jitted run below, test_curriculum). Then,
    on the same parts, a mutual evaluation mid-episode and one task's transitions. The run is
    jitted, as users' runs and the runs of test_resume.py are: it checks the records
    against values derived by hand, not a jitted function against op by op (the `[eager]` tests
    of test_curriculum.py run CAMRL's functions op by op; this run took 77 s so, jitted 17 s)."""
    cfg = camrl_config(similarity="embedding").replace(out=str(tmp_path / "run"), epochs=3)
    K = cfg.steps_per_epoch
    parts = build_parts(cfg, env=StepCounter())
    ctx, schedule = parts.ctx, parts.schedule
    try:
        with jax.disable_jit(False):
            run_dir = run_parts(parts, tmp_path / "run")
        # SPEC section 7: a mutual evaluation restores the evaluated tasks' env state,
        # observations and running episode statistics. After the run (8 + 3 * 2 steps) every
        # task is 2 steps into its 6-step episode; the pairs' episodes run to the time limit.
        before = (ctx.env.get_state(), ctx.obs.copy(), list(ctx.stats.running))
        assert before[0]["t"] == [2, 2, 2]  # mid-episode: a missing restore would show
        record = schedule.mutual_evaluation()
        assert record["mutual_eval_steps"] == 3 * 2 * 6  # every episode ran to its time limit
        state, obs, running = ctx.env.get_state(), ctx.obs, list(ctx.stats.running)
        assert state["obs"] == before[0]["obs"] and state["t"] == before[0]["t"]
        np.testing.assert_array_equal(obs, before[1])
        assert running == before[2]
        # one task's transitions (3 steps, before its time limit) chain obs to next_obs, and
        # its current observation moves on
        batch = schedule.positions.collect_task(1, 3, schedule.task.act)
        assert batch.obs.shape == (3, 5) and batch.action.shape == (3, 2)
        np.testing.assert_allclose(batch.next_obs[:-1], batch.obs[1:])
        assert not np.allclose(batch.obs[0], batch.obs[1])
        np.testing.assert_allclose(ctx.obs[1], batch.next_obs[-1])
    finally:
        parts.close()
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    # the mode: no draw in the warm-up epoch, then one draw u per epoch from the mode RNG
    draws = np.random.default_rng([cfg.seed, 1])
    expected = ["parallel"] + [
        "curriculum" if choose_mode(r["i_mul"], draws.uniform()) else "parallel"
        for r in records[1:]
    ]
    assert [r["mode"] for r in records] == expected == ["parallel", "parallel", "curriculum"]
    # the training steps: parallel epochs step every env together K times (epoch 0 after the
    # prefill's), the curriculum epoch trains each task alone for K steps
    assert [r["full_steps"] for r in records] == [cfg.prefill + K, K, 0]
    assert [r["task_steps"] for r in records] == [[cfg.prefill + K] * 3, [K] * 3, [K] * 3]
    # I_mul = mean of its terms; term (i) = exp(-n / a); at epoch 0 the histories are empty,
    # so z = 0 (term (ii) = 1) and no task has a return (term (iii) = 0)
    a, b = cfg.camrl.a, cfg.camrl.b
    for n, r in enumerate(records):
        assert r["i_mul"] == pytest.approx(np.mean(r["i_mul_terms"]), rel=1e-6)
        assert r["i_mul_terms"][0] == pytest.approx(np.exp(-n / a), rel=1e-6)
        assert r["i_mul_terms"][2] == 0.0  # T = 3 <= 5 tasks at c = 2 (indicator.py)
    assert records[0]["i_mul_terms"] == [1.0, 1.0, 0.0]
    assert records[0]["i_mul"] == pytest.approx(2 / 3)
    # term (ii) at epoch 1: one value per task (z = 0); at epoch 2: epoch 1's policy losses
    # z-scored against epochs 0 and 1 (population std, SPEC section 3)
    assert records[1]["i_mul_terms"][1] == pytest.approx(1.0, abs=1e-6)
    losses = np.array([records[0]["actor_loss"], records[1]["actor_loss"]])
    z = (losses[1] - losses.mean(0)) / (losses.std(0) + 1e-5)
    assert records[2]["i_mul_terms"][1] == pytest.approx(np.exp(-b * z.mean()), abs=1e-4)
    for r in records:
        assert len(r["mutual_pairs"]) == 3
        assert r["mutual_eval_steps"] == 3 * 2 * 6  # every episode ran to its time limit
    # B after the curriculum epoch: unit diagonal, a non-zero feasible off-diagonal part
    last = records[-1]
    B = np.array(last["transfer"])
    np.testing.assert_array_equal(np.diag(B), 1.0)
    off = B - np.eye(3)
    assert not np.allclose(off, 0.0)
    assert (off >= -1e-7).all() and (off.sum(axis=1) <= cfg.camrl.radius + 1e-6).all()
    assert sorted(last["order"]) == [0, 1, 2] and len(last["positions"]) == 3
    assert np.isfinite(last["actor_loss"]).all() and len(last["critic_loss"]) == 3
    for position in last["positions"]:
        assert len(position["terms"]) == 6 and len(position["lambdas"]) == 6
        assert len(position["gaps"]) == cfg.camrl.fw_iters
        assert len(position["candidates"]) == 3
    # mutual evaluation of the last epoch, with the final parameters: p_ij = the return of
    # policy i's episode on task j, replayed here on a fresh fake env
    performance = np.array(last["performance"], dtype=float)
    env = FakeTaskEnv()
    for i, j in last["mutual_pairs"]:
        for policy, target in ((i, j), (j, i)):
            by_hand = deterministic_return(parts, env, policy, target)
            assert performance[policy, target] == pytest.approx(by_hand, rel=1e-5)
            # its own policy does differently on that task: the policy index matters
            own = deterministic_return(parts, env, target, target)
            assert own != pytest.approx(by_hand, rel=1e-5)


def test_presets_and_their_errors():
    assert preset("amrl").zero_lambdas == (2, 3, 4) and preset("amrl").always_curriculum
    assert preset("d0").d == 0.0 and preset("a_inf").a == float("inf")
    with pytest.raises(ValueError, match="valid choices: default, paper, no_mode_switch, amrl"):
        preset("nope")


def test_prior_mt10_needs_its_tasks(tmp_path, monkeypatch):
    """Refused when the parts are built, and by `train` before the envs are."""
    with pytest.raises(ValueError, match="prior 'mt10' has no rank for task"):
        build_parts(camrl_config(prior="mt10"), env=FakeTaskEnv())
    cfg = camrl_config(prior="mt10").replace(tasks="cheetah-vel", out=str(tmp_path / "run"))
    monkeypatch.setattr("camrl_jax.train.RunContext", lambda *a, **k: pytest.fail("envs built"))
    with pytest.raises(ValueError, match=r"prior 'mt10' has no rank for task.*cheetah-vel-0"):
        train(cfg)


def test_position_step_compiles_once_over_a_real_run():
    """Jitted run with the critic cosine: after the parallel warm-up epoch, two curriculum
    epochs with mutual evaluations keep one compilation of the position step (its inputs keep
    their shapes and shardings)."""
    with jax.disable_jit(False):
        parts = build_parts(camrl_config(always_curriculum=True), env=FakeTaskEnv())
        parts.loop.prefill()
        for epoch in range(3):
            parts.schedule.epoch(epoch)
        position = parts.schedule._position
        assert position.trace_counter.n == 1 and position._cache_size() == 1


def test_a_nan_reward_in_a_curriculum_position_stops_the_run_naming_the_task():
    """The stepping of one task alone (`HostPositions.collect_task`) checks each step's
    reward: task 1's first NaN reward, in a curriculum epoch after the parallel warm-up."""
    from camrl_jax.train import NonFiniteError

    parts = build_parts(camrl_config(always_curriculum=True), env=FakeTaskEnv())
    with parts:
        parts.loop.prefill()
        parts.schedule.epoch(0)  # parallel (the warm-up)
        parts.ctx.env._nan_after = parts.ctx.env._calls  # every later step of task 1: NaN
        with pytest.raises(NonFiniteError, match=r"non-finite reward in task 'fake-1' after ") as e:
            parts.schedule.epoch(1)
        assert "collect_task" in [entry.name for entry in e.traceback]  # in a position


def test_single_task_camrl_is_sac_record_for_record(tmp_path):
    """SPEC section 6, T = 1: every epoch is parallel, so CAMRL trains exactly like SAC (two
    real runs, jitted)."""
    records = {}
    for algo in ("camrl", "sac"):
        cfg = camrl_config(always_curriculum=True).replace(
            algo=algo, epochs=3, out=str(tmp_path / algo)
        )
        with jax.disable_jit(False):
            run_dir = train(cfg, env=FakeTaskEnv(num_tasks=1))
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        records[algo] = [json.loads(x) for x in lines]
    shared = ("train_return", "critic_loss", "actor_loss", "eval_return", "actor_sq_norm")
    for camrl, sac in zip(records["camrl"], records["sac"], strict=True):
        assert camrl["mode"] == "parallel"
        for key in shared:
            assert camrl[key] == sac[key], key


@pytest.mark.parametrize("space", ["weights", "policy"])
def test_a_held_transfer_ratio_is_every_curriculum_record_s_parameter_space_ratio(tmp_path, space):
    """`camrl.transfer_ratio=0.1` (in either `transfer_space`, jitted run): every task's
    `omega_pull_ratio` in every curriculum record is 0.1 (the ratio of norms of one update,
    averaged over the position's updates), and the run stays finite. In function space the
    first position's task has no pull (`P` empty) and, where Frank-Wolfe left its row of `B`
    zero, no basis term either: nothing to hold, its ratio is 0."""
    cfg = camrl_config(always_curriculum=True, transfer_ratio=0.1, transfer_space=space)
    cfg = cfg.replace(epochs=3, out=str(tmp_path / space), init="independent")
    with jax.disable_jit(False):
        run_dir = train(cfg, env=FakeTaskEnv())
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    curriculum = [r for r in records if r.get("mode") == "curriculum"]
    assert len(curriculum) == 2
    for record in curriculum:
        ratio = np.asarray(record["omega_pull_ratio"])
        first, later = record["order"][0], record["order"][1:]
        np.testing.assert_allclose(ratio[later], 0.1, rtol=1e-4)
        row = np.delete(np.asarray(record["transfer"])[first], first)
        held = space == "weights" or np.any(row > 0)
        np.testing.assert_allclose(ratio[first], 0.1 if held else 0.0, rtol=1e-4)
        assert np.all(np.isfinite(record["actor_loss"]))
        for position in record["positions"]:  # J at the row Frank-Wolfe returns
            assert np.isfinite(position["final_value"])
