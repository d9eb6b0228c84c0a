"""Metaworld reference frames for the Rust metaworld `vision` test (driven by that test, not by hand).

frames: for each task (or the one given): builds it in `metaworld` 3.1.1 as metaworld_reference.py
does, with gymnasium's renderer set up the way the DreamerV3-family wrappers set it up for pixels
(`render_mode="rgb_array"`, `camera_name="corner2"`, 64 x 64) and corner2 moved to
`model.cam_pos[corner2] = [0.75, 0.075, 0.7]` at construction; resets with `np.random.seed(seed)`,
takes `steps` agent steps (2 env steps each) of seeded uniform [-1, 1] actions so that the pose is
not the reset pose, and writes into `<out>/<task>/`:
  S.json                  the start state, metaworld_reference.py's `dump_state` (what `actor
                          replay` / `MetaworldEnv::set_start` reads: put in, then `mj_forward`);
  frame.rgb               `env.render()` of that very state: raw RGB bytes, 64 x 64 x 3, H x W x C,
                          top row first (gymnasium flips MuJoCo's bottom-row-first read);
  frame_other_camera.rgb  the same state from `corner`, a camera the wrapper does not use, which
                          the test must tell apart.
Prints one JSON line per task: the file names, the cameras and their MuJoCo ids.

Renderer (gymnasium 1.4's MujocoRenderer -> OffScreenViewer): MuJoCo's default MjvOption (Metaworld
passes no visual_options: rangefinder rays on, but these models have no sensors; site groups 0-2
shown, and the Sawyer/task sites are group 0 with alpha 1, so they are drawn), default MjvPerturb,
mjCAT_ALL, an MjvScene of 1000 geoms, a fixed camera (mjCAMERA_FIXED, fixedcamid = corner2's id),
a 64 x 64 viewport at the corner of the XML's 640 x 480 offscreen buffer (the env only ever grows
offwidth/offheight; a 64 x 64 buffer gives the same pixels), the XML's visual settings (shadowsize
4096, offsamples 4). Orientation: corner2 is rolled past 90 degrees (its image-up axis points down
in the world), so this upright-for-the-camera frame shows the table above the arm; MuJoCo's raw
bottom-row-first read (what mujoco-py era wrappers got) is this frame flipped vertically.
Needs MUJOCO_GL=egl.
"""
import argparse, functools, json, os

import metaworld
import numpy as np
# The weld patch (applied on import), the env builder, the task table, the seeded actors and the
# state writer are metaworld_reference.py's (this script's folder is on sys.path when it runs).
import metaworld_reference as ref

SIZE = 64
CAMERA = "corner2"
CAMERA_POS = [0.75, 0.075, 0.7]  # what the wrappers write into model.cam_pos[corner2]
OTHER_CAMERA = "corner"  # not corner4: that is corner2 with this very cam_pos in the XML


def make(task):
    """ref.make(task), with the package constructor given the wrapper's render arguments."""
    envs = metaworld.env_dict.ALL_V3_ENVIRONMENTS
    key = f"{task}-v3"
    cls = envs[key]
    envs[key] = functools.partial(cls, render_mode="rgb_array", camera_name=CAMERA, width=SIZE,
                                  height=SIZE)
    try:
        env = ref.make(task)
    finally:
        envs[key] = cls
    env.model.cam_pos[env.model.camera(CAMERA).id] = CAMERA_POS
    return env


def render(env, camera):
    """env.render() from `camera` (the renderer resolved CAMERA by name at construction)."""
    renderer = env.mujoco_renderer
    renderer.camera_id = env.model.camera(camera).id
    image = env.render()
    assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8, (image.shape, image.dtype)
    return np.ascontiguousarray(image).tobytes()


def close(env):
    """Frees the env's GL objects while its own context is current, then the context. (Left to
    the garbage collector, a stale MjrContext deletes its GL names in whatever context is current
    then: the next env's, whose framebuffers have the same names.)"""
    viewer = env.mujoco_renderer.viewer
    viewer.make_context_current()
    viewer.con.free()
    env.close()


def frames(task, seed, steps, out):
    env = make(task)
    np.random.seed(seed)
    obs, _ = env.reset()
    act = ref.make_actor(task, "random", seed, -1.0, 1.0)
    for _ in range(steps):
        obs, _, _ = ref.agent_step(env, act(obs))
    folder = os.path.join(out, task)
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "S.json"), "w") as fh:
        json.dump(ref.dump_state(env, task), fh)
    # No step since the dump, and the package's step ends with mj_forward (after moving the goal
    # sites), so the kinematics drawn are those of the dumped state.
    files = {"state": "S.json", "frame": "frame.rgb", "frame_other_camera": "frame_other_camera.rgb"}
    for name, camera in (("frame", CAMERA), ("frame_other_camera", OTHER_CAMERA)):
        with open(os.path.join(folder, files[name]), "wb") as fh:
            fh.write(render(env, camera))
    close(env)
    print(json.dumps({"task": task, "seed": seed, "steps": steps, "dir": folder, **files,
                      "size": SIZE, "camera": CAMERA, "camera_id": env.model.camera(CAMERA).id,
                      "cam_pos": CAMERA_POS, "other_camera": OTHER_CAMERA,
                      "other_camera_id": env.model.camera(OTHER_CAMERA).id}), flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("mode", choices=["frames"])
    p.add_argument("--task", choices=sorted(ref.TASKS), help="one task; all 8 if left out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    # At least one step: the reset leaves stale kinematics (bodies and sites moved without an
    # mj_forward; 6 of the 8 reset frames differ from S.json's), a frame S.json cannot reproduce.
    if not 1 <= args.steps <= ref.EPISODE_AGENT_STEPS:
        raise SystemExit(f"--steps must be in 1..{ref.EPISODE_AGENT_STEPS}")
    for task in [args.task] if args.task else list(ref.TASKS):
        frames(task, args.seed, args.steps, args.out)


if __name__ == "__main__":
    main()
