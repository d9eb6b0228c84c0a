"""dm_control reference runs for tests/dmc_reference.rs (driven by that test, not run by hand).

trajectory: builds the task in dm_control 1.0.50, resets it with a seed, writes the start state
  (S.json for `actor replay`, numbers as exact decimal strings), a fixed random action sequence
  (A.json) and what dm_control returns for it (expected.jsonl: t = 0 is the reset observation, then
  one line per agent step of `repeat` control steps with summed reward). `--start goal` moves the
  reset state onto the goal first (reacher_hard, point_mass_maze), so that the reward is exercised.
starts: prints the flattened observations after `resets` consecutive resets of one seeded env,
  for the initial-state distribution check.

point_mass_maze is ExORL's task, which no package ships: it is built here from tandem's own
actor/assets/point_mass_maze.xml with a Task written from ExORL's description, so that check is
against this script, not against ExORL.
"""
import argparse
import collections
import json
import os
import sys

import numpy as np
from dm_control import suite
from dm_control.rl import control
from dm_control.suite import base, common
from dm_control.suite.utils import randomizers
from dm_control.utils import rewards
from dm_control import mujoco

# Model fields each task randomises, by element name: the `task` object of S.json.
TASK_FIELDS = {
    "reacher_hard": {"geom_pos": ["target"], "geom_size": ["target"]},
    "finger_turn_hard": {"site_pos": ["target"], "site_size": ["target"]},
}

DOMAIN_TASK = {
    "cheetah_run": ("cheetah", "run"),
    "walker_walk": ("walker", "walk"),
    "reacher_hard": ("reacher", "hard"),
    "cup_catch": ("ball_in_cup", "catch"),
    "finger_turn_hard": ("finger", "turn_hard"),
    "hopper_hop": ("hopper", "hop"),
    "quadruped_run": ("quadruped", "run"),
    "humanoid_walk": ("humanoid", "walk"),
}


class MazePhysics(mujoco.Physics):
    def mass_to_target_dist(self):
        return np.linalg.norm(self.named.data.geom_xpos["target"] - self.named.data.geom_xpos["pointmass"])


class PointMassMaze(base.Task):
    """ExORL's reach_bottom_right, as described: start in the top-left quadrant."""

    def initialize_episode(self, physics):
        randomizers.randomize_limited_and_rotational_joints(physics, self.random)
        physics.data.qpos[0] = self.random.uniform(-0.29, -0.15)
        physics.data.qpos[1] = self.random.uniform(0.15, 0.29)
        super().initialize_episode(physics)

    def get_observation(self, physics):
        obs = collections.OrderedDict()
        obs["position"] = physics.position()
        obs["velocity"] = physics.velocity()
        return obs

    def get_reward(self, physics):
        target_size = 0.015
        control_reward = rewards.tolerance(physics.control(), margin=1, value_at_margin=0, sigmoid="quadratic").mean()
        small_control = (control_reward + 4) / 5
        near_target = rewards.tolerance(physics.mass_to_target_dist(), bounds=(0, target_size), margin=target_size)
        return near_target * small_control


def make(task, seed, maze_xml):
    if task == "point_mass_maze":
        with open(maze_xml) as f:
            physics = MazePhysics.from_xml_string(f.read(), common.ASSETS)
        return control.Environment(physics, PointMassMaze(random=seed), time_limit=20)
    domain, name = DOMAIN_TASK[task]
    return suite.load(domain, name, task_kwargs={"random": seed})


def flat(observation):
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in observation.values()])


def exact(values):
    return [repr(float(x)) for x in np.asarray(values).ravel()]


def place_at_goal(task, physics):
    """A start where the reward is earned at once, for tasks whose random starts never earn any."""
    if task == "reacher_hard":
        physics.named.model.geom_pos["target"][:2] = physics.named.data.geom_xpos["finger"][:2]
    elif task == "point_mass_maze":
        physics.data.qpos[:] = physics.named.data.geom_xpos["target"][:2]
    else:
        raise ValueError(f"no goal start for {task}")
    physics.after_reset()


def trajectory(args):
    env = make(args.task, args.seed, args.maze_xml)
    ts = env.reset()
    physics = env.physics
    if args.start == "goal":
        place_at_goal(args.task, physics)
        ts = ts._replace(observation=env.task.get_observation(physics))
    named = physics.named.model
    state = {
        "qpos": exact(physics.data.qpos),
        "qvel": exact(physics.data.qvel),
        "act": exact(physics.data.act),
        "qacc_warmstart": exact(physics.data.qacc_warmstart),
        "time": repr(float(physics.data.time)),
        "task": {
            field: {name: exact(getattr(named, field)[name]) for name in names}
            for field, names in TASK_FIELDS.get(args.task, {}).items()
        },
    }
    spec = env.action_spec()
    rng = np.random.RandomState(args.seed + 1)
    # Four decimals: JSON numbers that every parser reads to the same double.
    actions = np.round(rng.uniform(spec.minimum, spec.maximum, size=(args.steps,) + spec.shape), 4)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "state.json"), "w") as f:
        json.dump(state, f)
    with open(os.path.join(args.out, "actions.json"), "w") as f:
        json.dump(actions.tolist(), f)
    with open(os.path.join(args.out, "expected.jsonl"), "w") as f:
        f.write(json.dumps({"t": 0, "reward": 0.0, "discount": 1.0, "obs": flat(ts.observation).tolist()}) + "\n")
        for t, action in enumerate(actions, start=1):
            reward = 0.0
            for _ in range(args.repeat):
                ts = env.step(action)
                reward += ts.reward
                if ts.last():
                    break
            line = {"t": t, "reward": float(reward), "discount": float(ts.discount), "obs": flat(ts.observation).tolist()}
            f.write(json.dumps(line) + "\n")


def starts(args):
    env = make(args.task, args.seed, args.maze_xml)
    obs = [flat(env.reset().observation).tolist() for _ in range(args.resets)]
    json.dump({"obs": obs}, sys.stdout)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("command", choices=["trajectory", "starts"])
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--resets", type=int, default=200)
    p.add_argument("--start", choices=["reset", "goal"], default="reset")
    p.add_argument("--out")
    p.add_argument("--maze-xml")
    args = p.parse_args()
    {"trajectory": trajectory, "starts": starts}[args.command](args)


if __name__ == "__main__":
    main()
