"""Metaworld reference runs for the Rust metaworld port (driven by the Rust tests, not by hand).

Drives the real `metaworld` 3.1.1 package (on MuJoCo 3.17) in the setting of the DreamerV3-family
wrapper: goal observable (as in MT1), a fresh random task vector at every reset drawn from numpy's
global RNG (`np.random.seed(seed)` first), reward version v2, action repeat 2 (one agent step = two
env steps with the same action: rewards summed, success = max, observation of the second), 250
agent steps = 500 env steps per episode. `trajectory` also takes another repeat (`--action-repeat
1`: one env step per agent step, 500 per episode, so that step 1 shows the reset's frame as its
previous frame).

Modes:
  trajectory  reset, write DIR/S.json (start state, numbers as exact decimal strings), DIR/A.json
              (agent actions: `random` uniform in [-1.3, 1.3] to exercise clipping, or `expert`,
              the package's scripted policy + N(0, 0.1) noise) and DIR/expected.jsonl (t = 0 is the
              reset, then one line per agent step).
  selfcheck   puts a second env into S.json's state the way the Rust side does and replays 250
              agent steps on both; prints the max abs differences (must be ~0).
  starts      one JSON line per consecutive reset: the observation and the episode constants.
  rollouts    random-policy (uniform [-1, 1]) episodes: return, any success, final success.
  bench       agent steps per second of the package (resets included).

The reset observation (t = 0) is the package's: for lever-pull and window-open it is read from
stale kinematics (their reset_model moves a body without mj_forward), so it cannot be recomputed
from S.json; S.json's prev_obs carries it into step 1.

The package needs one fix for MuJoCo 3.17 (see `reset_mocap_welds` below); nothing else is
changed, all its quirks (two `reset_model` calls per reset, stale kinematics read in some
`reset_model`s, live views used as "initial" positions) are kept on purpose.
"""
import argparse
import json
import os
import time
import warnings

import mujoco
import numpy as np

import metaworld
from metaworld import policies
from metaworld.sawyer_xyz_env import SawyerMocapBase

warnings.filterwarnings("ignore")  # the scripted policies warn about their own gains

ACTION_REPEAT = 2
MAX_PATH_LENGTH = 500  # env steps: the package refuses a step beyond
EPISODE_AGENT_STEPS = MAX_PATH_LENGTH // ACTION_REPEAT

# MuJoCo 3.17 weld eq_data (mjNEQDATA = 12): [0:3] anchor (in body2's frame), [3:6] relpose
# position, [6:10] relpose quaternion (w, x, y, z), [10] torquescale, [11] a flag the compiler sets
# to 1 when it computed the relpose itself from qpos0 (mj_setConst then recomputes [3:10]) and
# leaves 0 when the relpose was given explicitly. The package writes 11 values (written for
# mjNEQDATA = 11): anchor 0, relpose pos 0, quat (-1, 0, 0, 0), torquescale 5. Its relpose is
# explicit, so the flag is 0 (it has no effect on stepping; it only matters to mj_setConst).
WELD_EQ_DATA = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0, 0.0]


def reset_mocap_welds(self):
    """Replacement for SawyerMocapBase.reset_mocap_welds, writing all 12 weld entries."""
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.neq):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i] = WELD_EQ_DATA


SawyerMocapBase.reset_mocap_welds = reset_mocap_welds

# Per task: the scripted policy, the model bodies/sites `reset_model` moves, and the per-episode
# attributes (beyond the common ones) that the v2 reward reads.
COMMON_EPISODE = ["obj_init_pos", "_target_pos", "init_tcp", "init_left_pad", "init_right_pad"]
TASKS = {
    "assembly": (policies.SawyerAssemblyV3Policy, ["peg"], ["pegTop"], []),
    "basketball": (policies.SawyerBasketballV3Policy, ["basket_goal"], ["goal"], []),
    "button-press": (policies.SawyerButtonPressV3Policy, ["box"], [], ["_obj_to_target_init"]),
    "lever-pull": (policies.SawyerLeverPullV3Policy, ["lever"], ["goal"], ["_lever_pos_init"]),
    "peg-insert-side": (policies.SawyerPegInsertionSideV3Policy, ["box"], ["goal"],
                        ["peg_head_pos_init"]),
    "pick-place": (policies.SawyerPickPlaceV3Policy, [], ["goal"], []),
    "soccer": (policies.SawyerSoccerV3Policy, ["goal_whole"], ["goal"], []),
    "window-open": (policies.SawyerWindowOpenV3Policy, ["window"], ["goal"],
                    ["window_handle_pos_init"]),
}


def make(task):
    """The env as the wrapper builds it (what MT1's set_task amounts to, plus unfrozen goals)."""
    env = metaworld.env_dict.ALL_V3_ENVIRONMENTS[f"{task}-v3"]()
    env._partially_observable = False
    env._freeze_rand_vec = False
    env._set_task_called = True
    del env.sawyer_observation_space  # cached for the hidden goal at construction: recompute
    return env


def agent_step(env, action, repeat=ACTION_REPEAT):
    """`repeat` env steps with the same action: (obs of the last, summed reward, max success)."""
    reward, success = 0.0, False
    for _ in range(repeat):
        obs, r, _, _, info = env.step(action)
        reward += float(r)
        success = success or bool(info["success"])
    return obs, reward, success


def strs(x):
    """Exact decimal strings (shortest round-trip repr) of the floats in x."""
    return [repr(float(v)) for v in np.ravel(x)]


def episode_constants(env, task):
    """The per-episode attributes the task's v2 reward and observation read, name -> floats.

    Note: init_left_pad / init_right_pad are live views into data.xpos in the package (so they are
    the *current* pad positions at every step); their value here is the one at dump time.
    """
    out = {}
    for attr in COMMON_EPISODE + TASKS[task][3]:
        out[attr.lstrip("_")] = np.atleast_1d(np.asarray(getattr(env, attr), dtype=np.float64))
    return out


def model_fields(env, task):
    _, bodies, sites, _ = TASKS[task]
    return ({b: env.model.body(b).pos.copy() for b in bodies},
            {s: env.model.site(s).pos.copy() for s in sites})


def dump_state(env, task):
    """The start state S.json holds: everything the next mj_step and the reward depend on."""
    d = env.data
    body_pos, site_pos = model_fields(env, task)
    return {
        "qpos": strs(d.qpos), "qvel": strs(d.qvel), "qacc_warmstart": strs(d.qacc_warmstart),
        "time": repr(float(d.time)), "mocap_pos": strs(d.mocap_pos[0]),
        "mocap_quat": strs(d.mocap_quat[0]), "ctrl": strs(d.ctrl),
        "prev_obs": strs(env._prev_obs),
        "task": {"body_pos": {k: strs(v) for k, v in body_pos.items()},
                 "site_pos": {k: strs(v) for k, v in site_pos.items()},
                 "episode": {k: strs(v) for k, v in episode_constants(env, task).items()}},
    }


def load_state(env, task, state):
    """Put a fresh env into a dumped state the way the Rust side does: model fields, then
    mj_resetData, qpos/qvel/qacc_warmstart/time/mocap/ctrl, mj_forward, episode attributes."""
    m, d = env.model, env.data
    f = lambda xs: np.array([float(x) for x in xs])
    for name, pos in state["task"]["body_pos"].items():
        m.body(name).pos = f(pos)
    for name, pos in state["task"]["site_pos"].items():
        m.site(name).pos = f(pos)
    mujoco.mj_resetData(m, d)
    d.qpos[:], d.qvel[:] = f(state["qpos"]), f(state["qvel"])
    d.qacc_warmstart[:], d.time = f(state["qacc_warmstart"]), float(state["time"])
    d.mocap_pos[0], d.mocap_quat[0] = f(state["mocap_pos"]), f(state["mocap_quat"])
    d.ctrl[:] = f(state["ctrl"])
    mujoco.mj_forward(m, d)
    env.curr_path_length = 0
    env._prev_obs = f(state["prev_obs"])
    episode = state["task"]["episode"]
    for attr in COMMON_EPISODE + TASKS[task][3]:
        v = f(episode[attr.lstrip("_")])
        setattr(env, attr, v[0] if attr == "_obj_to_target_init" else v)
    # Live views in the package, re-created on this env's data (a stored copy would be wrong).
    env.init_left_pad = env.get_body_com("leftpad")
    env.init_right_pad = env.get_body_com("rightpad")
    if task == "basketball":  # _target_pos aliases data.site('goal').xpos (= hooplink origin)
        assert np.array_equal(env.data.site("goal").xpos, env._target_pos)
        env._target_pos = env.data.site("goal").xpos


def make_actor(task, policy, seed, low=-1.3, high=1.3):
    """action(obs) for the random or the expert (scripted + N(0, 0.1)) policy, seeded by `seed`."""
    rng = np.random.default_rng(seed)
    if policy == "random":
        return lambda obs: rng.uniform(low, high, 4)
    expert = TASKS[task][0]()
    return lambda obs: expert.get_action(obs).astype(np.float64) + rng.normal(0.0, 0.1, 4)


def reset(task, seed):
    env = make(task)
    np.random.seed(seed)
    obs, _ = env.reset()
    return env, obs


def cmd_trajectory(args):
    if args.action_repeat < 1:
        raise SystemExit("--action-repeat must be >= 1")
    most = MAX_PATH_LENGTH // args.action_repeat
    if args.steps > most:
        raise SystemExit(f"--steps must be <= {most} (one episode at action repeat {args.action_repeat})")
    env, obs = reset(args.task, args.seed)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "S.json"), "w") as fh:
        json.dump(dump_state(env, args.task), fh)
    act = make_actor(args.task, args.policy, args.seed)
    actions = []
    lines = [{"t": 0, "reward": 0, "success": False, "obs": obs.tolist()}]
    for t in range(1, args.steps + 1):
        a = act(obs)
        actions.append(strs(a))
        obs, reward, success = agent_step(env, a, args.action_repeat)
        lines.append({"t": t, "reward": reward, "success": success, "obs": obs.tolist(),
                      "qpos": env.data.qpos.tolist(), "mocap_pos": env.data.mocap_pos[0].tolist()})
    with open(os.path.join(args.out, "A.json"), "w") as fh:
        json.dump(actions, fh)
    with open(os.path.join(args.out, "expected.jsonl"), "w") as fh:
        fh.writelines(json.dumps(line) + "\n" for line in lines)


def cmd_selfcheck(args):
    """Reference env vs a second env loaded from the JSON-round-tripped start state."""
    worst = 0.0
    for policy in ("random", "expert"):
        ref, obs = reset(args.task, args.seed)
        state = json.loads(json.dumps(dump_state(ref, args.task)))
        twin = make(args.task)
        load_state(twin, args.task, state)
        act = make_actor(args.task, policy, args.seed)
        d_obs = d_rew = d_qpos = 0.0
        successes = mismatched = 0
        for _ in range(EPISODE_AGENT_STEPS):
            a = act(obs)
            obs, r1, s1 = agent_step(ref, a)
            obs2, r2, s2 = agent_step(twin, a.copy())
            d_obs = max(d_obs, float(np.abs(obs - obs2).max()))
            d_rew = max(d_rew, abs(r1 - r2))
            d_qpos = max(d_qpos, float(np.abs(ref.data.qpos - twin.data.qpos).max()))
            successes += s1
            mismatched += s1 != s2
        worst = max(worst, d_obs, d_rew, d_qpos, float(mismatched))
        print(json.dumps({"task": args.task, "policy": policy, "max_abs_diff_obs": d_obs,
                          "max_abs_diff_reward": d_rew, "max_abs_diff_qpos": d_qpos,
                          "success_mismatches": mismatched, "success_steps": successes}))
    print(json.dumps({"task": args.task, "max_abs_diff": worst, "ok": worst <= 1e-12}))
    if worst > 1e-12:
        raise SystemExit(1)


def cmd_starts(args):
    env = make(args.task)
    np.random.seed(args.seed)
    for _ in range(args.resets):
        obs, _ = env.reset()
        body_pos, site_pos = model_fields(env, args.task)
        print(json.dumps({"obs": obs.tolist(),
                          "episode": {k: v.tolist() for k, v in
                                      episode_constants(env, args.task).items()},
                          "body_pos": {k: v.tolist() for k, v in body_pos.items()},
                          "site_pos": {k: v.tolist() for k, v in site_pos.items()}}))


def cmd_rollouts(args):
    env = make(args.task)
    np.random.seed(args.seed)
    act = make_actor(args.task, "random", args.seed, -1.0, 1.0)
    for _ in range(args.episodes):
        obs, _ = env.reset()
        ret, any_success, success = 0.0, False, False
        for _ in range(EPISODE_AGENT_STEPS):
            obs, reward, success = agent_step(env, act(obs))
            ret += reward
            any_success = any_success or success
        print(json.dumps({"return": ret, "success": any_success, "final_success": success}))


def cmd_bench(args):
    env = make(args.task)
    np.random.seed(args.seed)
    actions = np.random.default_rng(args.seed).uniform(-1.0, 1.0, (args.steps, 4))
    start = time.perf_counter()
    env.reset()
    done = 0
    for t in range(args.steps):
        if t > 0 and t % EPISODE_AGENT_STEPS == 0:
            env.reset()
        agent_step(env, actions[t])
        done += 1
        if time.perf_counter() - start > 1.5:
            break
    elapsed = time.perf_counter() - start
    print(json.dumps({"agent_steps_per_second": done / elapsed,
                      "env_steps_per_second": ACTION_REPEAT * done / elapsed}))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)

    def add(name, fn, **extra):
        p = sub.add_parser(name)
        p.add_argument("--task", required=True, choices=sorted(TASKS))
        p.add_argument("--seed", type=int, default=0)
        for flag, kw in extra.items():
            p.add_argument(f"--{flag}", **kw)
        p.set_defaults(fn=fn)

    add("trajectory", cmd_trajectory, steps={"type": int, "required": True},
        out={"required": True}, policy={"choices": ["random", "expert"], "default": "random"},
        **{"action-repeat": {"type": int, "default": ACTION_REPEAT}})
    add("selfcheck", cmd_selfcheck)
    add("starts", cmd_starts, resets={"type": int, "required": True})
    add("rollouts", cmd_rollouts, episodes={"type": int, "required": True})
    add("bench", cmd_bench, steps={"type": int, "default": 10000})
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
