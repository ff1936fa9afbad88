"""CLEVR-Robot physics, relations, rewards, termination, seeding and solvability, on real MuJoCo."""

import math

import mujoco
import numpy as np
import pytest

from inclet.envs import instructions as ins
from inclet.envs.clevr_robot import BALL_RADIUS, BOX_HIGH, BOX_LOW, DIRECTIONS, ClevrRobotEnv, sample_start
from inclet.envs.clevr_solver import ClevrSolver

# Balls well apart, none touching a wall: red, blue, green, purple, cyan.
SPREAD = np.array([[-0.35, 0.5], [0.35, 0.5], [0.0, 0.2], [-0.35, -0.1], [0.35, -0.1]])
REL = {"behind": (0, 1), "in front of": (0, -1), "to the left of": (-1, 0), "to the right of": (1, 0)}


def make(task_id: str, **kwargs) -> ClevrRobotEnv:
    env = ClevrRobotEnv(**kwargs)
    env.reset(seed=0, options={"task_id": task_id})
    return env


def placed(first: int, second: int, offset) -> np.ndarray:
    """SPREAD with ball ``first`` moved to ``second + offset`` (the ball it displaces goes to a free spot)."""
    xy = SPREAD.copy()
    xy[second] = (0.0, 0.2)
    xy[first] = xy[second] + np.asarray(offset)
    for i in range(5):
        if i not in (first, second):
            spots = [(-0.4, -0.12), (0.4, -0.12), (-0.4, 0.5), (0.4, 0.5)]
            xy[i] = spots[[j for j in range(5) if j not in (first, second)].index(i)]
    return xy


def test_spaces():
    env = ClevrRobotEnv()
    assert env.action_space.n == 40
    assert env.observation_space.shape == (10,)
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert set(info) >= {"task_id", "instruction", "is_success", "task_index", "goal", "split"}
    assert np.allclose(obs.reshape(5, 2), env.ball_positions())


@pytest.mark.parametrize("direction", range(8))
def test_push_moves_chosen_ball_in_chosen_direction(direction):
    env = make("red_behind_blue")
    for ball in (0, 2, 4):
        before = env.set_ball_positions(SPREAD).reshape(5, 2)
        after, *_ = env.step(8 * ball + direction)
        moved = after.reshape(5, 2) - before
        unit = DIRECTIONS[direction] / np.linalg.norm(DIRECTIONS[direction])
        assert moved[ball] @ unit > 0.04
        assert abs(moved[ball][0] * unit[1] - moved[ball][1] * unit[0]) < 0.005
        assert np.abs(np.delete(moved, ball, axis=0)).max() < 1e-3


@pytest.mark.parametrize("task", ins.tasks("clevr_robot"), ids=lambda t: t.id)
def test_relation_true_and_false_on_placed_states(task):
    colours = ins.clevr_colours()
    first, second = colours.index(task.goal[0]), colours.index(task.goal[2])
    u = np.array(REL[task.goal[1]], dtype=float)
    p = np.array([-u[1], u[0]])
    env = make(task.id)
    cases = {
        "along, touching": (0.27 * u, True),
        "along, just inside": (0.38 * u, True),
        "diagonal inside the sector": (0.25 * u + 0.2 * p, True),
        "too far": (0.41 * u, False),
        "outside the sector": (0.2 * u + 0.26 * p, False),
        "opposite side": (-0.3 * u, False),
        "beside": (0.3 * p, False),
    }
    for name, (offset, expected) in cases.items():
        env.set_ball_positions(placed(first, second, offset))
        assert env.is_success() is expected, name


def _target_distance(obs, task):
    colours = ins.clevr_colours()
    xy = np.asarray(obs, dtype=float).reshape(5, 2)
    a, b = xy[colours.index(task.goal[0])], xy[colours.index(task.goal[2])]
    return float(np.linalg.norm(a - (b + 0.195 * np.array(REL[task.goal[1]]))))


def test_success_gives_bonus_and_terminates():
    task = ins.task("clevr_robot", "red_behind_blue")
    env = make(task.id)
    before = env.set_ball_positions(placed(0, 1, (0.0, 0.43)))
    assert not env.is_success()
    after, reward, terminated, truncated, info = env.step(3)  # push red toward -y, onto blue
    assert terminated and not truncated and info["is_success"]
    expected = 10 * (_target_distance(before, task) - _target_distance(after, task)) + 100
    assert reward == pytest.approx(expected, abs=1e-4)


def test_shaped_reward_and_timeout_penalty():
    task = ins.task("clevr_robot", "blue_left_of_green")
    env = make(task.id, max_steps=50)
    obs = env.set_ball_positions(placed(1, 2, (0.35, 0.0)))  # blue right of green: far from solved
    for step in range(50):
        action = 8 * 1 + (0 if step % 2 else 2)  # blue back and forth along x: progress both ways
        new, reward, terminated, truncated, info = env.step(action)
        shaped = 10 * (_target_distance(obs, task) - _target_distance(new, task))
        assert not terminated and not info["is_success"]
        assert truncated is (step == 49)
        assert reward == pytest.approx(shaped - (10 if step == 49 else 0), abs=1e-4)
        obs = new


def test_starts_are_inside_the_box_apart_and_unsolved():
    env = ClevrRobotEnv(split="all")
    for seed in range(300):
        obs, info = env.reset(seed=seed)
        xy = obs.reshape(5, 2)
        assert np.all(xy >= np.array(BOX_LOW) - 1e-6) and np.all(xy <= np.array(BOX_HIGH) + 1e-6)
        gaps = [math.dist(xy[i], xy[j]) for i in range(5) for j in range(i)]
        assert min(gaps) >= 0.26 - 1e-6
        assert not info["is_success"] and not env.is_success()


def test_starts_are_uniform_draws_in_the_box_rejected_while_balls_overlap():
    """The very starts of the plain rejection sampler (one `rng.uniform` over the box per candidate)."""

    def reference(rng: np.random.Generator) -> np.ndarray:
        xy = []
        while len(xy) < 5:
            candidate = rng.uniform(BOX_LOW, BOX_HIGH)
            if all(np.hypot(*(candidate - p)) >= 2 * BALL_RADIUS for p in xy):
                xy.append(candidate)
        return np.array(xy)

    for seed in range(20):
        ours, theirs = np.random.default_rng(seed), np.random.default_rng(seed)
        for _ in range(50):
            assert np.array_equal(sample_start(ours), reference(theirs))
        assert ours.random() == theirs.random()


def test_seeding_reproduces_episodes():
    def rollout(seed):
        env = ClevrRobotEnv(split="all")
        obs, info = env.reset(seed=seed)
        actions = np.random.default_rng(seed).integers(40, size=20)
        trace = [obs]
        for a in actions:
            obs, *_ = env.step(int(a))
            trace.append(obs)
        return info["instruction"], np.array(trace)

    (text_a, trace_a), (text_b, trace_b) = rollout(11), rollout(11)
    assert text_a == text_b and np.array_equal(trace_a, trace_b)
    assert not np.array_equal(trace_a[0], rollout(12)[1][0])


def test_the_scene_without_midphase_makes_the_same_contacts_as_with_it():
    """The scene skips MuJoCo's midphase for speed; that must not move a ball (walls and pushes included)."""

    def trace(midphase: bool) -> np.ndarray:
        env = ClevrRobotEnv(split="all")
        if midphase:
            env.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)
        env.reset(seed=3)
        xs = []
        for a in np.random.default_rng(3).integers(40, size=400):
            obs, _, terminated, truncated, _ = env.step(int(a))
            xs.append(obs)
            if terminated or truncated:
                xs.append(env.reset()[0])
        return np.array(xs)

    assert ClevrRobotEnv().model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MIDPHASE
    assert np.array_equal(trace(midphase=True), trace(midphase=False))


def test_reset_options_and_splits():
    env = ClevrRobotEnv(split="test", tasks=["green_behind_blue", "blue_right_of_red"])
    seen = set()
    for seed in range(40):
        _, info = env.reset(seed=seed)
        assert info["split"] == "test"
        texts = {s.text for s in ins.instructions("clevr_robot", "test", info["task_id"])}
        assert info["instruction"] in texts
        seen.add(info["task_id"])
    assert seen == {"green_behind_blue", "blue_right_of_red"}
    _, info = env.reset(options={"task_id": "blue_right_of_red", "split": "train"})
    assert info["task_id"] == "blue_right_of_red" and info["split"] == "train"
    _, info = env.reset(options={"instruction": "Push the green ball behind the blue ball"})
    assert info["task_id"] == "green_behind_blue" and info["goal"] == ("green", "behind", "blue")
    with pytest.raises(ValueError):
        env.reset(options={"task_id": "red_behind_blue"})


@pytest.mark.parametrize("task", ins.tasks("clevr_robot"), ids=lambda t: t.id)
def test_every_goal_is_solvable_by_the_scripted_policy(task):
    env = ClevrRobotEnv(split="all", tasks=[task.id])
    solver = ClevrSolver(task.goal)
    episodes, solved = 30, 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + 100 * task.index + episode)
        solver.reset()
        for _ in range(50):
            obs, _, terminated, truncated, info = env.step(solver(obs))
            if terminated or truncated:
                break
        solved += info["is_success"]
    assert solved / episodes >= 0.9
