"""dm_control reference frames and render speed for tests/dmc_vision.rs (driven by that test).

frames: for each task: builds it in dm_control 1.0.50, resets it with a seed, takes `steps` control steps
of seeded random actions (so that the pose is not the reset pose), and writes into `<out>/<task>/`
the physics state (state.json, in `actor replay`'s S.json format, numbers as exact decimal
strings) and the frame DreamerV3's DMC setting renders from it: `physics.render(64, 64,
camera_id=...)` (camera 2 for quadruped, else 0), raw RGB bytes, H x W x C, top row first
(frame.rgb), and the same from camera 1, a camera DreamerV3 does not use (frame_other_camera.rgb),
which the test must tell apart.
Needs MUJOCO_GL=egl.
"""
import argparse
import json
import os

import numpy as np
from dm_control import suite

# The task table, the randomised model fields and the exact-float writer are dmc_reference.py's
# (this script's folder is on sys.path when it runs).
from dmc_reference import DOMAIN_TASK, TASK_FIELDS, exact


def frame(task, seed, steps, out):
    domain, name = DOMAIN_TASK[task]
    env = suite.load(domain, name, task_kwargs={"random": seed})
    env.reset()
    spec = env.action_spec()
    rng = np.random.RandomState(seed + 1)
    for _ in range(steps):
        env.step(rng.uniform(spec.minimum, spec.maximum, size=spec.shape))
    physics = env.physics
    named = physics.named.model
    state = {
        "qpos": exact(physics.data.qpos),
        "qvel": exact(physics.data.qvel),
        "act": exact(physics.data.act),
        "qacc_warmstart": exact(physics.data.qacc_warmstart),
        "time": repr(float(physics.data.time)),
        "task": {
            field: {n: exact(getattr(named, field)[n]) for n in names}
            for field, names in TASK_FIELDS.get(task, {}).items()
        },
    }
    camera_id = 2 if domain == "quadruped" else 0
    image = physics.render(64, 64, camera_id=camera_id)
    assert image.shape == (64, 64, 3) and image.dtype == np.uint8, (image.shape, image.dtype)
    folder = os.path.join(out, task)
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "state.json"), "w") as f:
        json.dump(state, f)
    with open(os.path.join(folder, "frame.rgb"), "wb") as f:
        f.write(np.ascontiguousarray(image).tobytes())
    with open(os.path.join(folder, "frame_other_camera.rgb"), "wb") as f:
        f.write(np.ascontiguousarray(physics.render(64, 64, camera_id=1)).tobytes())


def main():
    p = argparse.ArgumentParser()
    p.add_argument("command", choices=["frames"])
    p.add_argument("--tasks", required=True, help="comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--out")
    args = p.parse_args()
    for task in args.tasks.split(","):
        frame(task, args.seed, args.steps, args.out)


if __name__ == "__main__":
    main()
