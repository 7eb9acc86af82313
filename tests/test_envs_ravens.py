"""Ravens on PyBullet (`camrl_jax/envs/ravens`): the reward against hand-made poses (RAVENS.md
section 5, check 3), the floating suction primitive, and the tasks built so far solved by
their goal (one oracle move)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from camrl_jax.envs.ravens.bodies import bowl
from camrl_jax.envs.ravens.env import RavensEnv, action_to_primitive, primitive_to_action
from camrl_jax.envs.ravens.goals import (
    NO_SYMMETRY,
    GoalStep,
    Progress,
    is_match,
    object_points,
)
from camrl_jax.envs.ravens.obs import FEATURES, OBS_DIM, ROWS
from camrl_jax.envs.ravens.oracle import oracle_action
from camrl_jax.envs.ravens.tasks import TASKS, kd_split
from camrl_jax.envs.ravens.world import World, quaternion_yaw, yaw_quaternion
from camrl_jax.envs.registry import RAVENS10_TASKS


@pytest.fixture
def world():
    w = World()
    yield w
    w.close()


def at(x, y, yaw=0.0, z=0.02):
    return (x, y, z), yaw_quaternion(yaw)


def test_is_match_on_ravens_own_examples():
    """A pyramid block (symmetry pi/2) at 90 + 10 deg matches and 20 deg off does not; the kit
    star (symmetry 2 pi / 5) at 72 deg matches; a red block 4.9 cm from a bowl matches at the
    bowl's 5 cm tolerance with yaw ignored; 1.1 cm off fails at the default tolerance."""
    target = at(0.5, 0.0)
    assert is_match(at(0.5, 0.0, math.radians(100)), target, math.pi / 2)
    assert not is_match(at(0.5, 0.0, math.radians(20)), target, math.pi / 2)
    assert is_match(at(0.5, 0.0, math.radians(72)), target, 2 * math.pi / 5)
    assert is_match(at(0.549, 0.0, 2.0), target, 0.0, pos_eps=0.05)
    assert not is_match(at(0.511, 0.0), target, NO_SYMMETRY)
    assert not is_match(at(0.5, 0.0, math.radians(16)), target, NO_SYMMETRY)


def test_object_points_are_ravens_2_cm_grid():
    """1 point for a 1 cm block, 2 x 2 x 2 for a 4 cm cube, 5 x 3 x 3 for a palletizing box."""
    assert object_points((0.01, 0.01, 0.01)).shape == (3, 1)
    assert object_points((0.04, 0.04, 0.04)).shape == (3, 8)
    assert object_points((0.09, 0.0567, 0.0567)).shape == (3, 45)
    np.testing.assert_allclose(object_points((0.01, 0.01, 0.01))[:, 0], -0.005)


def test_reward_increments_go_negative_and_finished_steps_stay_locked_in(world):
    """Two pose steps of 0.5 each (two boxes, 0.25 per box): a box on its target earns its
    share; leaving it again gives the share back (a negative increment); a finished step is
    popped and never revisited."""
    a = world.box((0.04,) * 3, at(0.4, 0.0))
    b = world.box((0.04,) * 3, at(0.6, 0.0))
    targets = [at(0.4, 0.2), at(0.6, 0.2)]
    steps = [
        GoalStep([(a, 0.0), (b, 0.0)], np.eye(2), targets, False, True, "pose", [], 0.5),
        GoalStep([(a, 0.0)], np.ones((1, 1)), [at(0.5, -0.3)], False, True, "pose", [], 0.5),
    ]
    progress = Progress(list(steps))
    move = lambda body, pose: world.p.resetBasePositionAndOrientation(
        body, *pose, physicsClientId=world.client
    )
    assert progress.reward(world) == 0.0
    move(a, targets[0])
    assert progress.reward(world) == pytest.approx(0.25)
    move(a, at(0.4, 0.0))
    assert progress.reward(world) == pytest.approx(-0.25)
    move(a, targets[0]), move(b, targets[1])
    assert progress.reward(world) == pytest.approx(0.5) and len(progress.goals) == 1
    move(b, at(0.6, 0.0))  # the finished step is not looked at again
    move(a, at(0.5, -0.3))
    assert progress.reward(world) == pytest.approx(0.5) and progress.done()
    assert progress.rewards == pytest.approx(1.0) and progress.reward(world) == 0.0


def test_zone_reward_is_the_fraction_of_points_inside(world):
    """A 4 cm cube (8 points) half over a zone's edge: 4 of 8 points inside."""
    cube = world.box((0.04,) * 3, at(0.5, 0.05))
    zone = (at(0.5, 0.0, z=0.0), (0.1, 0.1))
    goal = GoalStep([(cube, 0.0)], np.ones((1, 1)), [], False, False, "zone", [zone], 1.0)
    assert Progress([goal]).step_reward(world) == pytest.approx(0.5)


def test_the_suction_moves_a_box_and_turns_it(world):
    """Picked off-centre, placed with theta: the grip keeps the pick point's offset, so the box
    lands with its centre at place + the offset turned by theta; an empty pick and a fixed
    body's pick move nothing."""
    box = world.box((0.04, 0.06, 0.04), at(0.4, 0.1))
    wall = world.box((0.05, 0.05, 0.05), at(0.6, -0.2, z=0.025), mass=0.0)
    world.settle()
    assert world.pick_place((0.4, 0.11), (0.6, 0.2), math.pi / 2)
    position, orientation = world.pose(box)
    # the centre, (0, -1 cm) from the pick point, turned by pi / 2: (+1 cm, 0) from the place
    np.testing.assert_allclose(position[:2], (0.6 + 0.01, 0.2), atol=2e-3)
    assert quaternion_yaw(orientation) == pytest.approx(math.pi / 2, abs=0.02)
    assert position[2] == pytest.approx(0.02, abs=2e-3)  # on the table
    before = world.pose(box)
    assert not world.pick_place((0.3, -0.4), (0.5, 0.0), 0.0)  # nothing there
    assert not world.pick_place((0.6, -0.2), (0.5, 0.0), 0.0)  # fixed
    np.testing.assert_allclose(world.pose(box)[0], before[0], atol=1e-4)
    assert world.pose(wall)[0] == pytest.approx((0.6, -0.2, 0.025))


MAX_STEPS = {
    "block-insertion": 3, "place-red-in-green": 10, "towers-of-hanoi": 14, "align-box-corner": 3,
    "stack-block-pyramid": 12, "palletizing-boxes": 30, "assembling-kits": 10, "packing-boxes": 20,
    "manipulating-rope": 20, "sweeping-piles": 20,
}  # fmt: skip
# the oracle completes these every time (RAVENS.md 5, check 1); rope and sweeping mostly
PARTIAL = ("manipulating-rope", "sweeping-piles")
# each oracle move's reward where it is fixed (red-in-green: 1/n_blocks; zones: a box's points)
OBJECT_REWARDS = {"block-insertion": [1.0], "towers-of-hanoi": [1 / 7] * 7,
                  "align-box-corner": [1.0], "stack-block-pyramid": [1 / 6] * 6,
                  "assembling-kits": [1 / 5] * 5}  # fmt: skip


def oracle_episode(env, seed: int):
    """One episode of Ravens' oracle on test seed `seed`: the rewards, the last info and the
    observations."""
    obs, info = env.reset(seed=seed)
    rewards, seen, rng = [], [obs], np.random.default_rng(seed)
    for _ in range(env.task.max_steps):
        action = oracle_action(env.world, env.scene, rng)
        if action is None:
            break
        obs, reward, terminated, truncated, info = env.step(action)
        rewards.append(reward)
        seen.append(obs)
        if terminated or truncated:
            break
    return rewards, info, np.stack(seen)


def test_the_ten_tasks_in_the_paper_s_order():
    assert list(TASKS) == [
        "block-insertion", "place-red-in-green", "towers-of-hanoi", "align-box-corner",
        "stack-block-pyramid", "palletizing-boxes", "assembling-kits", "packing-boxes",
        "manipulating-rope", "sweeping-piles",
    ]  # fmt: skip
    assert {name: task.max_steps for name, task in TASKS.items()} == MAX_STEPS
    assert tuple(TASKS) == RAVENS10_TASKS  # the registry's list (pure data) names the same


@pytest.mark.parametrize("name", [n for n in TASKS if n not in PARTIAL])
def test_the_oracle_completes_every_task_in_its_number_of_moves(name):
    """RAVENS.md 5, checks 1-3 on 4 test seeds (2 for palletizing): the oracle completes the
    episode (total reward 1, success), in Ravens' number of moves (1, n_blocks, 7, 1, 6, 18, 5,
    n_boxes), each move earning its share; every object in the workspace inside it at the
    start; the same seed gives the same observations."""
    env = RavensEnv(name)
    try:
        assert env.task.max_steps == MAX_STEPS[name]
        seeds = (1, 3) if name == "palletizing-boxes" else (1, 3, 5, 7)  # 2 s an episode
        for seed in seeds:
            rewards, info, seen = oracle_episode(env, seed)
            assert info["success"] and info["score"] == pytest.approx(1.0)
            assert min(rewards) > 0 and sum(rewards) == pytest.approx(1.0)
            goal_objects = len(env.scene.objects)
            expected = {"towers-of-hanoi": 7}.get(name, goal_objects)
            assert len(rewards) == expected
            if name in OBJECT_REWARDS:
                np.testing.assert_allclose(rewards, OBJECT_REWARDS[name], atol=1e-6)
            first = seen[0][: ROWS * FEATURES].reshape(ROWS, FEATURES)
            objects = first[first[:, 1] == 1]  # palletizing: the boxes spawned, one
            assert len(objects) == (1 if name == "palletizing-boxes" else goal_objects)
            assert np.all(np.abs(objects[:, 5:7]) < 1)
        np.testing.assert_array_equal(oracle_episode(env, seeds[-1])[2], seen)  # deterministic
    finally:
        env.close()


@pytest.mark.parametrize(("name", "seed", "moves"), [("manipulating-rope", 5, 4),
                                                      ("sweeping-piles", 1, None)])  # fmt: skip
def test_the_oracle_drags_the_rope_and_sweeps_the_pile_into_place(name, seed, moves):
    """Rope (dragged, the farthest bead to its nearest free target; increments go negative when
    a drag pulls placed beads away) and sweeping (the farthest cube pushed towards the zone's
    centre) on a test seed the oracle completes (it does not complete every one: README): the
    increments sum to the total, success within the limit."""
    env = RavensEnv(name)
    try:
        rewards, info, _ = oracle_episode(env, seed)
        assert info["success"] and sum(rewards) == pytest.approx(info["score"], abs=1e-6)
        assert len(rewards) == moves if moves else len(rewards) <= env.task.max_steps
    finally:
        env.close()


def test_actions_map_onto_the_workspace_and_back():
    pick, place, theta = action_to_primitive([-1, 1, 1, -1, 0.5])
    assert pick == (0.25, 0.5) and place == (0.75, -0.5) and theta == pytest.approx(math.pi / 2)
    action = primitive_to_action((0.4, 0.1), (0.6, -0.2), 3 * math.pi / 2)
    back = action_to_primitive(action)
    np.testing.assert_allclose([*back[0], *back[1]], [0.4, 0.1, 0.6, -0.2], atol=1e-6)
    assert back[2] == pytest.approx(-math.pi / 2, abs=1e-6)  # wrapped to (-pi, pi]


@pytest.mark.parametrize("name", [n for n in TASKS if n != "sweeping-piles"])  # its pile: 52 s
def test_the_env_steps_rewards_truncates_and_repeats_itself(name):
    """Wasted picks (empty table) until `max_steps` truncate with reward 0; the observation is
    `OBS_DIM` finite numbers with a goal object's row, invalid rows all zero; the same seed
    and actions give the same observations."""
    env = RavensEnv(name)
    try:
        runs = []
        for _ in range(2):
            obs, info = env.reset(seed=3)
            seen = [obs]
            assert obs.shape == (OBS_DIM,) and np.all(np.isfinite(obs)) and not info["success"]
            table = obs[: ROWS * FEATURES].reshape(ROWS, FEATURES)
            assert table[:, 1].sum() >= 1 and np.all(table[table[:, 0] == 0] == 0)
            wasted = primitive_to_action((0.26, -0.49), (0.5, 0.0), 0.0)
            for t in range(env.task.max_steps):
                obs, reward, terminated, truncated, info = env.step(wasted)
                seen.append(obs)
                assert reward == 0.0 and not terminated
                assert truncated == (t == env.task.max_steps - 1)
            runs.append(np.stack(seen))
        np.testing.assert_array_equal(runs[0], runs[1])
    finally:
        env.close()


def test_packing_boxes_k_d_split_has_ravens_box_counts_and_sizes():
    """RAVENS.md 1.8, simulated over 5000 draws: 1-17 boxes, mean 5.1, median 4, never more
    than 20; 5 cm tall, sides 0.03-0.10 m with 1 cm gaps. Here 2000 draws of our split."""
    rng = np.random.default_rng(0)
    counts, sides = [], []
    for _ in range(2000):
        sx, sy = rng.uniform(0.05, 0.30, 2)
        leaves = kd_split(rng, np.array([0.01, 0.01, 0.0]), np.array([sx - 0.01, sy - 0.01, 0.05]))
        counts.append(len(leaves))
        sides += [hi - lo for lo, hi in leaves]
    sides = np.array(sides)
    assert 4.8 < np.mean(counts) < 5.4 and np.median(counts) == 4 and max(counts) <= 20
    assert np.all(sides[:, 2] == 0.05) and sides[:, :2].min() >= 0.03 - 1e-9
    assert sides[:, :2].max() <= 0.10 + 1e-9


def test_a_cube_placed_in_a_bowl_rests_on_its_floor(world):
    """RAVENS.md 5.5: a 4 cm cube put into a fixed bowl stays in it, on the floor."""
    bowl_pose = at(0.5, 0.1, 0.3, z=0.0)
    bowl(world, bowl_pose, mass=0.0)
    cube = world.box((0.04,) * 3, at(0.4, -0.2))
    world.settle()
    assert world.pick_place((0.4, -0.2), (0.5, 0.1), 0.0)
    world.step(240)
    position = world.pose(cube)[0]
    assert math.dist(position[:2], (0.5, 0.1)) < 0.005
    assert position[2] == pytest.approx(0.024, abs=2e-3)


def test_assembling_kits_draws_the_test_shapes_in_evaluation_episodes():
    """Ravens' `mode='test'`: evaluation episodes (`reset(options={'test': True})`) draw the
    unseen shapes 14-19, training episodes 0-13; the prisms stand 2 cm tall."""
    env = RavensEnv("assembling-kits")
    try:
        for test, pool in ((False, range(14)), (True, range(14, 20))):
            for seed in range(3):
                env.reset(seed=seed, options={"test": test})
                assert set(env.scene.groups) <= set(pool)
        for body in env.scene.objects:  # a 2 cm prism: a ray at its origin meets its top
            position = env.world.pose(body)[0]
            hit, point = env.world.body_under(*position[:2])
            assert hit == body and point[2] == pytest.approx(0.02, abs=0.002)
    finally:
        env.close()


def test_the_ravens10_suite_steps_its_ten_tasks_and_evaluates_on_test_scenes():
    """`make_env('ravens10')` (sync): 10 tasks of 732 observations and 5 actions, episodes up
    to 30 steps; inside `evaluation()` a reset draws an evaluation scene (the kits' unseen
    shapes); a run's defaults for the suite (`SUITE_DEFAULTS`) unless given."""
    from camrl_jax.envs import make_env

    env = make_env("ravens10", seed=0, vector_strategy="sync")
    try:
        assert env.task_names == tuple(TASKS) and (env.obs_dim, env.act_dim) == (OBS_DIM, 5)
        assert env.max_episode_steps == 30 and env.get_state() is None
        obs = env.reset()
        assert obs.shape == (10, OBS_DIM) and np.all(np.isfinite(obs))
        kits = env.task_names.index("assembling-kits")
        with env.evaluation():
            env.reset_task(kits)
            assert set(env.vector_env.envs[kits].unwrapped.scene.groups) <= set(range(14, 20))
        assert not env.vector_env.envs[kits].unwrapped.test_mode
    finally:
        env.close()
    import run

    assert run.parse_args(["--tasks", "ravens10"])[1].steps_per_epoch == 30
    assert run.parse_args(["--tasks", "towers-of-hanoi", "--prefill", "400"])[1].prefill == 400
    assert run.parse_args([])[1].steps_per_epoch == 500


def test_make_oracle_writes_its_table_as_plain_numbers(tmp_path):
    """`experiments/oracle.py` (`make oracle`): `oracle.json` per task with plain numbers, read
    back as a user would; a task set of another suite is refused in one line."""
    import json

    import oracle

    assert (
        oracle.main(["--tasks", "block-insertion", "--episodes", "2", "--out", str(tmp_path)]) == 0
    )
    table = json.loads((tmp_path / "oracle.json").read_text())
    row = table["block-insertion"]
    assert row["episodes"] == 2 and row["completion"] == 1.0 and row["mean_length"] == 1.0
    assert row["mean_total_reward"] == pytest.approx(1.0) and row["cpu_s_per_episode"] > 0
    assert oracle.main(["--tasks", "mt3", "--episodes", "1", "--out", str(tmp_path)]) == 2


def test_make_demos_keeps_completed_oracle_episodes_of_train_seeds(tmp_path):
    """`experiments/demos.py` (`make demos`): per task an `.npz` of the kept episodes'
    transitions (the pyramid's 6 moves each, rewards summing to 1 per episode) and
    `demos.json` with the rejection rate, loaded as a user would."""
    import json

    import demos

    argv = ["--tasks", "stack-block-pyramid", "--demos", "2", "--out", str(tmp_path)]
    assert demos.main([*argv, "--no-progress"]) == 0
    data = np.load(tmp_path / "stack-block-pyramid.npz")
    assert data["obs"].shape == (12, OBS_DIM) and data["action"].shape == (12, 5)
    assert data["episode"].tolist() == [0] * 6 + [1] * 6
    for k in (0, 1):
        assert data["reward"][data["episode"] == k].sum() == pytest.approx(1.0)
    assert data["terminated"].tolist() == [False] * 5 + [True] + [False] * 5 + [True]
    summary = json.loads((tmp_path / "demos.json").read_text())["stack-block-pyramid"]
    assert summary == {"kept": 2, "rejected": 0, "rejection_rate": 0.0, "transitions": 12}


def test_a_run_reads_make_demos_and_refuses_a_missing_demos_folder_in_one_line(tmp_path, capsys):
    """What `make demos` writes is what the imitation phase reads (block-insertion: one move
    per episode, terminal); `make experiment DEMOS=<no such folder>` stops before any
    environment is built with one line that names the folder and how to write it."""
    import demos
    import run

    from camrl_jax.imitation import load_demos

    argv = ["--tasks", "block-insertion", "--demos", "2", "--out", str(tmp_path / "d")]
    assert demos.main([*argv, "--no-progress"]) == 0
    (loaded,) = load_demos(str(tmp_path / "d"), ["block-insertion"], OBS_DIM, 5)
    assert loaded.obs.shape == (2, OBS_DIM) and loaded.terminal.tolist() == [1.0, 1.0]
    capsys.readouterr()
    missing = str(tmp_path / "nowhere")
    out = str(tmp_path / "run")
    assert run.main(["--tasks", "block-insertion", "--demos", missing, "--out", out]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "nowhere' does not exist; `make demos" in line


def test_sync_and_async_envs_give_the_same_observations():
    """RAVENS.md 5, check 7: the same seed and actions, bitwise-equal observations and rewards
    in sync and async mode (two tasks, a few oracle-free random steps)."""
    from camrl_jax.envs import make_env

    actions = np.random.default_rng(0).uniform(-1, 1, (4, 2, 5)).astype(np.float32)
    runs = {}
    for strategy in ("sync", "async"):
        env = make_env("block-insertion,stack-block-pyramid", seed=5, vector_strategy=strategy)
        try:
            seen = [env.reset()]
            for a in actions:
                result = env.step(a)
                seen += [result.obs, result.reward[None]]
            runs[strategy] = seen
        finally:
            env.close()
    for a, b in zip(runs["sync"], runs["async"], strict=True):
        np.testing.assert_array_equal(a, b)


def test_hanoi_disks_slide_over_the_rods_and_rest_on_each_other():
    """RAVENS.md 5, check 5: after the oracle's 7 moves the three disks sit on rod 2, each on
    the one below (tops at 1, 2 and 3 cm above the stand's panel), not on the rod's tip."""
    env = RavensEnv("towers-of-hanoi")
    try:
        oracle_episode(env, 3)
        rod = env.scene.targets[2][0]
        for k, body in enumerate(env.scene.objects):  # disk 0 the smallest, on top
            position = env.world.pose(body)[0]
            assert math.dist(position[:2], rod[:2]) < 0.01
            assert position[2] == pytest.approx(0.035 - 0.01 * k, abs=0.002)
    finally:
        env.close()
