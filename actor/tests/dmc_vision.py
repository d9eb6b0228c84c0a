"""dm_control reference frames and render speed for tests/dmc_vision.rs (driven by that test).

frames: for each task: builds it in dm_control 1.0.50, resets it with a seed, takes `steps` control steps
of seeded random actions (so that the pose is not the reset pose), and writes into `<out>/<task>/`
the physics state (state.json, in `actor replay`'s S.json format, numbers as exact decimal
strings) and the frame DreamerV3's DMC setting renders from it: `physics.render(64, 64,
camera_id=...)` (camera 2 for quadruped, else 0), raw RGB bytes, H x W x C, top row first
(frame.rgb), and the same from camera 1, a camera DreamerV3 does not use (frame_other_camera.rgb),
which the test must tell apart.
bench: agent steps per second of DreamerV3's vision loop in dm_control (2 control steps, then one
  64x64 frame), with the `paper` preset (the suite's visual defaults) or `fast` (shadow map 0,
  multisampling 0, every reflectance 0, set before the first render creates the GL context);
  prints one JSON object.
Needs MUJOCO_GL=egl.
"""
import argparse
import json
import os
import time

import numpy as np
from dm_control import suite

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

# Model fields each task randomises, by element name: the `task` object of S.json.
TASK_FIELDS = {
    "reacher_hard": {"geom_pos": ["target"], "geom_size": ["target"]},
    "finger_turn_hard": {"site_pos": ["target"], "site_size": ["target"]},
}


def exact(values):
    return [repr(float(x)) for x in np.asarray(values).ravel()]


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


def bench(task, preset, steps):
    domain, name = DOMAIN_TASK[task]
    env = suite.load(domain, name, task_kwargs={"random": 0})
    physics = env.physics
    if preset == "fast":
        physics.model.vis.quality.shadowsize = 0
        physics.model.vis.quality.offsamples = 0
        physics.model.mat_reflectance[:] = 0
    camera_id = 2 if domain == "quadruped" else 0
    spec = env.action_spec()
    rng = np.random.RandomState(1)
    env.reset()
    physics.render(64, 64, camera_id=camera_id)  # creates the GL context outside the timing
    start = time.perf_counter()
    for _ in range(steps):
        action = rng.uniform(spec.minimum, spec.maximum, size=spec.shape)
        for _ in range(2):
            if env.step(action).last():
                env.reset()
        physics.render(64, 64, camera_id=camera_id)
    rate = steps / (time.perf_counter() - start)
    print(json.dumps({"env": f"dmc/{task}", "preset": preset, "steps_per_second": rate}))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("command", choices=["frames", "bench"])
    p.add_argument("--tasks", required=True, help="comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--preset", choices=["paper", "fast"], default="paper")
    p.add_argument("--out")
    args = p.parse_args()
    for task in args.tasks.split(","):
        if args.command == "frames":
            frame(task, args.seed, args.steps, args.out)
        else:
            bench(task, args.preset, args.steps)


if __name__ == "__main__":
    main()
