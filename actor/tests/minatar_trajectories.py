"""Replays episodes of tandem's MinAtar games in the reference package `minatar` 1.0.15.

Driven by the `trajectories_match_the_reference_under_the_same_random_draws` unit tests in
`actor/src/env/minatar/trajectory_check.rs`. Reads one JSON object from stdin:
`{"game", "ramping", "episodes": [{"draws": [["u", x] | ["b", k], ...], "actions": [...]}]}`, where
`draws` are the game's random draws in the order tandem made them ("u": a uniform in [0, 1),
"b": an index in 0..n). The package's generator is replaced by one that hands out exactly those
draws, sticky actions are off, and the actions are applied one by one. Writes one JSON object:
`{"channels": [names in index order], "episodes": [{"steps": [[reward, terminal, state bits], ...], "draws_used": n, "error": str|null}]}`
where the state bits are the 10x10xC grid in H, W, C order as a '0'/'1' string.
"""
import json
import sys

import numpy as np
from minatar import Environment


class Replay:
    """Stands in for the game's numpy RandomState, handing out tandem's draws in order."""

    def __init__(self, draws):
        self.draws = draws
        self.used = 0

    def _next(self, kind):
        if self.used >= len(self.draws):
            raise RuntimeError(f"the reference asks for draw {self.used} ({kind}); tandem made only {len(self.draws)}")
        k, v = self.draws[self.used]
        if k != kind:
            raise RuntimeError(f"draw {self.used}: the reference asks for {kind!r}, tandem drew {k!r}")
        self.used += 1
        return v

    def rand(self, *size):
        if not size:
            return self._next("u")
        return np.array([self._next("u") for _ in range(size[0])])

    def randint(self, low, high=None, size=None):
        if high is None:
            low, high = 0, low
        if size is None:
            return low + self._next("b")
        return np.array([low + self._next("b") for _ in range(size)])

    def choice(self, seq):
        return seq[self._next("b")]


def bits(state):
    return "".join("1" if v else "0" for v in np.asarray(state, dtype=bool).reshape(-1))


def main():
    job = json.load(sys.stdin)
    env = Environment(job["game"], sticky_action_prob=0.0, difficulty_ramping=job["ramping"])
    out = []
    for episode in job["episodes"]:
        replay = Replay(episode["draws"])
        env.env.random = replay
        steps, error = [], None
        try:
            env.reset()
            steps.append([0, False, bits(env.state())])
            for a in episode["actions"]:
                reward, terminal = env.act(a)
                steps.append([int(reward), bool(terminal), bits(env.state())])
                if terminal:
                    break
        except Exception as e:  # reported to the Rust side, which prints it with the step
            error = f"{type(e).__name__}: {e}"
        out.append({"steps": steps, "draws_used": replay.used, "error": error})
    channels = sorted(env.env.channels, key=env.env.channels.get)
    json.dump({"channels": channels, "episodes": out}, sys.stdout)


if __name__ == "__main__":
    main()
