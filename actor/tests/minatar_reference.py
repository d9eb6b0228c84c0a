"""Random-policy episodes of the reference package `minatar` 1.0.15, summarised for
`actor/tests/minatar_reference.rs`, which plays the same policy in tandem and compares.

Usage: minatar_reference.py GAME EPISODES SEED POLICY TIME_LIMIT HORIZON STRIDE

The env is `minatar.Environment(GAME)` with its defaults (sticky actions 0.1, difficulty ramping
on), one instance for all episodes, as tandem's slot. POLICY is `uniform` (each of the 6 actions
with probability 1/6), `up` (up with probability 2/3, else uniform) or `left_then_right` (left as
an episode's first action, right after it: with it, sticky actions show, and whether the last
action of the previous episode sticks into the next). An episode ends at a game
over or after TIME_LIMIT actions (0: no limit). Frame t is the state after t actions (frame 0
after reset). Prints one JSON object:
- `returns`, `lengths`: per episode;
- `occupancy`: per episode, the mean over its frames t with t % STRIDE == 0 (STRIDE > 1 keeps
  long episodes cheap) of each frame feature: per channel c (in
  order), the number of active cells, the sum of their column indices and the sum of their row
  indices (features 3c, 3c+1, 3c+2);
- `profile`: for frames t < HORIZON, `alive[t]` (episodes with a frame t), and per feature (and a
  last column for the reward of the action that led to frame t) the sum and the sum of squares
  over episodes.
"""
import json
import sys

import numpy as np
from minatar import Environment


def main():
    game, episodes, seed, policy, time_limit, horizon, stride = sys.argv[1:]
    episodes, seed, time_limit, horizon, stride = map(int, (episodes, seed, time_limit, horizon, stride))
    env = Environment(game)
    env.seed(seed)
    rng = np.random.RandomState(seed + 1)
    n_features = 3 * env.state_shape()[2]
    alive = np.zeros(horizon, dtype=np.int64)
    sums = np.zeros((horizon, n_features + 1))
    squares = np.zeros((horizon, n_features + 1))
    cells = np.arange(100)
    weights = np.stack([np.ones(100), cells % 10, cells // 10]).astype(float)  # count, column, row

    def features(s):
        return (weights @ s.reshape(100, -1)).T.reshape(-1)
    returns, lengths, occupancy = [], [], []

    def record(t, reward, total):
        if t >= horizon and t % stride:
            return
        state = env.state()
        if t % stride == 0:
            total += state  # the features are linear in the state: sum the states, featurise at the end
        if t < horizon:
            f = features(state.astype(float))
            alive[t] += 1
            sums[t, :-1] += f
            squares[t, :-1] += f * f
            sums[t, -1] += reward
            squares[t, -1] += reward * reward

    for _ in range(episodes):
        env.reset()
        total = np.zeros(env.state_shape())
        record(0, 0.0, total)
        ret, t, terminal = 0.0, 0, False
        actions, ups = rng.randint(6, size=2501), rng.rand(2501) < 2.0 / 3.0
        while not terminal and (time_limit == 0 or t < time_limit):
            if t % 2501 == 0 and t > 0:
                actions, ups = rng.randint(6, size=2501), rng.rand(2501) < 2.0 / 3.0
            k = t % 2501
            if policy == "left_then_right":
                action = 1 if t == 0 else 3
            else:
                action = 2 if policy == "up" and ups[k] else int(actions[k])
            reward, terminal = env.act(action)
            ret += reward
            t += 1
            record(t, float(reward), total)
        returns.append(ret)
        lengths.append(t)
        occupancy.append((features(total) / (t // stride + 1)).tolist())
    json.dump(
        {
            "returns": returns,
            "lengths": lengths,
            "occupancy": occupancy,
            "profile": {"alive": alive.tolist(), "sums": sums.tolist(), "squares": squares.tolist()},
        },
        sys.stdout,
    )


if __name__ == "__main__":
    main()
