"""Minari datasets to and from tandem's episode stream (run by `buffer-server export|import --format minari`).

The buffer-server and this script talk over a pipe, one episode per frame: an 8-byte little-endian
length, then an uncompressed `.npz` archive with DreamerV3's replay keys (the layout of
`buffer-server export`: `image` or `vector`, `action`, `reward`, `is_first`, `is_last`,
`is_terminal`, one entry per step, the action that led to each step, zeros on the first). A
length of 0 ends the stream.

Minari's layout (minari 0.5.4, HDF5): per episode T+1 observations, T actions, rewards,
terminations and truncations. An episode of L tandem steps is T = L - 1 Minari steps: step t's
action and reward are tandem's of step t+1, termination is is_terminal of step t+1, and the last
step is truncated when the episode is last without being terminal.

  write  --root DIR --id ID --obs JSON --action JSON --env ENV --dataset NAME
         reads frames on stdin, writes DIR/ID/data/{metadata.json, main_data.hdf5} through
         minari's own storage (lossless: no JPEG), prints a JSON summary; the dataset appears
         only complete (written under a hidden name, renamed at the end).
  read   --path PATH
         a Minari dataset (its folder, its data/ folder, or an id under MINARI_DATASETS_PATH)
         to frames on stdout; the first frame's archive holds only `spec` (JSON: obs, action,
         id, env spec). Errors name the episode and field, and exit 2.
"""

import argparse
import io
import json
import os
import shutil
import struct
import sys
from pathlib import Path

import numpy as np

# Episodes written to HDF5 per call (each call opens and closes the file): bounded memory.
FLUSH_BYTES = 32 << 20


class Refused(Exception):
    pass


def read_frames(stream):
    while True:
        head = stream.read(8)
        if len(head) < 8:
            raise Refused("the episode stream ended without its end mark (the buffer-server died?)")
        (n,) = struct.unpack("<Q", head)
        if n == 0:
            return
        body = stream.read(n)
        if len(body) < n:
            raise Refused("the episode stream was cut inside an episode")
        with np.load(io.BytesIO(body)) as z:
            yield {k: z[k] for k in z.files}


def write_frame(stream, arrays):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    body = buf.getvalue()
    stream.write(struct.pack("<Q", len(body)))
    stream.write(body)


def spaces(obs, action):
    import gymnasium as gym

    if "Vector" in obs:
        o = gym.spaces.Box(-np.inf, np.inf, (obs["Vector"]["dim"],), np.float32)
    else:
        i = obs["Image"]
        o = gym.spaces.Box(0, 255, (i["height"], i["width"], i["channels"]), np.uint8)
    if "Discrete" in action:
        a = gym.spaces.Discrete(action["Discrete"]["n"])
    else:
        c = action["Continuous"]
        a = gym.spaces.Box(c["low"], c["high"], (c["dim"],), np.float32)
    return o, a


def to_minari(ep, discrete):
    """One tandem episode (L steps) as a Minari episode buffer (T = L - 1 steps)."""
    from minari.data_collector import EpisodeBuffer

    obs = ep["image"] if "image" in ep else ep["vector"]
    action = ep["action"][1:]
    action = action.astype(np.int64) if discrete else action.astype(np.float32)
    terminal = ep["is_terminal"][1:].astype(bool)
    truncated = np.zeros_like(terminal)
    if len(truncated) and ep["is_last"][-1] and not ep["is_terminal"][-1]:
        truncated[-1] = True
    infos = {}
    if "success" in ep:
        # As Minari's collector records infos: the reset's first, then one per step (T + 1).
        infos["success"] = ep["success"].astype(bool)
    return EpisodeBuffer(
        observations=obs,
        actions=action,
        rewards=ep["reward"][1:].astype(np.float64),
        terminations=terminal,
        truncations=truncated,
        infos=infos or None,
    )


def write(args):
    from minari import __version__
    from minari.dataset.minari_storage import MinariStorage

    obs, action = json.loads(args.obs), json.loads(args.action)
    discrete = "Discrete" in action
    final = Path(args.root).resolve() / args.id
    if final.exists():
        raise Refused(f"{final} exists: export into another folder, or remove it first")
    tmp = final.parent / f".{final.name}.exporting"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        o, a = spaces(obs, action)
        storage = MinariStorage.new(tmp / "data", observation_space=o, action_space=a, data_format="hdf5", jpeg_encoding=False)
        pending, size, episodes, steps, skipped = [], 0, 0, 0, 0
        for ep in read_frames(sys.stdin.buffer):
            if len(ep["reward"]) < 2:
                skipped += 1
                continue
            buf = to_minari(ep, discrete)
            pending.append(buf)
            size += sum(v.nbytes for v in ep.values())
            episodes, steps = episodes + 1, steps + len(ep["reward"]) - 1
            if size >= FLUSH_BYTES:
                storage.update_episodes(pending)
                pending, size = [], 0
        if pending:
            storage.update_episodes(pending)
        storage.update_metadata(
            {
                "dataset_id": args.id,
                "minari_version": __version__,
                "author": {"tandem"},
                "algorithm_name": f"DreamerV3 ({args.regime or 'unknown'} regime, tandem)",
                "description": f"The tandem dataset {args.dataset!r} of env {args.env}: every finished episode, "
                f"as stored by the buffer-server.",
                "tandem_env": args.env,
                "tandem_dataset": args.dataset,
            }
        )
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(json.dumps({"id": args.id, "path": str(final), "episodes": episodes, "steps": steps, "skipped_one_step": skipped}))


def dataset_path(path):
    p = Path(path)
    if not p.exists() and not p.is_absolute():
        if ".." in p.parts:
            raise Refused(f"dataset id {path!r} holds '..': give a Minari dataset id (namespace/name-vN) or a folder")
        from minari.storage.datasets_root_dir import get_dataset_path

        p = Path(get_dataset_path(path))
    if (p / "data" / "metadata.json").exists():
        return p / "data"
    if (p / "metadata.json").exists():
        return p
    raise Refused(f"{p}: no metadata.json (looked in {p / 'data'} and {p}): not a Minari dataset folder")


def space_spec(space, what):
    """(tandem spec, the key of a Dict space or None)."""
    import gymnasium as gym

    key = None
    if isinstance(space, gym.spaces.Dict):
        if len(space.spaces) != 1:
            raise Refused(
                f"{what}: a Dict space of {sorted(space.spaces)}: tandem stores one observation array per step "
                f"(an image or a vector); export one key"
            )
        ((key, space),) = space.spaces.items()
    if isinstance(space, gym.spaces.Discrete):
        if what == "observation_space":
            raise Refused(f"{what}: Discrete observations: tandem takes vectors or images")
        if space.start != 0:
            raise Refused(f"{what}: Discrete({space.n}, start={space.start}): tandem's actions start at 0")
        return {"Discrete": {"n": int(space.n)}}, key
    if isinstance(space, gym.spaces.Box):
        if what == "action_space":
            if len(space.shape) != 1:
                raise Refused(f"{what}: Box of shape {space.shape}: continuous actions are a vector")
            lo, hi = float(np.min(space.low)), float(np.max(space.high))
            return {"Continuous": {"dim": int(space.shape[0]), "low": lo, "high": hi}}, key
        if len(space.shape) == 1:
            return {"Vector": {"dim": int(space.shape[0])}}, key
        if len(space.shape) == 3 and space.dtype == np.uint8:
            h, w, c = space.shape
            return {"Image": {"height": int(h), "width": int(w), "channels": int(c)}}, key
        raise Refused(f"{what}: Box of shape {space.shape} and dtype {space.dtype}: tandem takes (D,) vectors or (H, W, C) uint8 images")
    raise Refused(f"{what}: {type(space).__name__} spaces cannot be represented in tandem (it takes Box, a one-key Dict, and Discrete actions)")


def from_minari(i, ep, obs_key, obs_spec, action_spec):
    """One Minari episode as a tandem episode (L = T + 1 steps), or a Refused naming episode and field."""
    where = f"episode {i}"
    obs = ep["observations"]
    if obs_key is not None:
        obs = obs[obs_key]
    obs = np.asarray(obs)
    rewards = np.asarray(ep["rewards"], dtype=np.float64)
    term = np.asarray(ep["terminations"]).astype(bool)
    trunc = np.asarray(ep["truncations"]).astype(bool)
    actions = np.asarray(ep["actions"])
    t = len(rewards)
    if t == 0:
        raise Refused(f"{where}: no steps")
    for name, arr in (("actions", actions), ("terminations", term), ("truncations", trunc)):
        if len(arr) != t:
            raise Refused(f"{where}, field {name}: {len(arr)} entries, but rewards has {t}")
    if len(obs) != t + 1:
        raise Refused(f"{where}, field observations: {len(obs)} entries, but an episode of {t} steps has {t + 1}")
    bad = np.flatnonzero(~np.isfinite(rewards))
    if len(bad):
        raise Refused(f"{where}, field rewards: step {bad[0]} is {rewards[bad[0]]}")
    if "Vector" in obs_spec:
        want = (t + 1, obs_spec["Vector"]["dim"])
        obs_key_out, obs = "vector", obs.astype(np.float32)
    else:
        s = obs_spec["Image"]
        want = (t + 1, s["height"], s["width"], s["channels"])
        obs_key_out = "image"
    if obs.shape != want:
        raise Refused(f"{where}, field observations: shape {obs.shape}, the space says {want}")
    if obs_key_out == "vector":
        bad = np.flatnonzero(~np.isfinite(obs).all(axis=1))
        if len(bad):
            raise Refused(f"{where}, field observations: step {bad[0]} is not finite")
    if "Discrete" in action_spec:
        n = action_spec["Discrete"]["n"]
        flat = actions.reshape(t, -1)
        if flat.shape[1] != 1:
            raise Refused(f"{where}, field actions: shape {actions.shape}, a Discrete space's actions are (T,) indices")
        flat = flat[:, 0]
        bad = np.flatnonzero((flat < 0) | (flat >= n) | (flat != np.round(flat)))
        if len(bad):
            raise Refused(f"{where}, field actions: step {bad[0]} is {flat[bad[0]]}, outside Discrete({n})")
        act = np.concatenate([[0], flat]).astype(np.int32)
    else:
        c = action_spec["Continuous"]
        if actions.shape != (t, c["dim"]):
            raise Refused(f"{where}, field actions: shape {actions.shape}, the space says {(t, c['dim'])}")
        bad = np.argwhere(~((actions >= c["low"]) & (actions <= c["high"])))
        if len(bad):
            s, k = bad[0]
            raise Refused(f"{where}, field actions: step {s} value {actions[s, k]} is outside [{c['low']}, {c['high']}]")
        act = np.concatenate([np.zeros((1, c["dim"])), actions]).astype(np.float32)
    if term[:-1].any() or trunc[:-1].any():
        s = int(np.flatnonzero(term[:-1] | trunc[:-1])[0])
        raise Refused(f"{where}, fields terminations/truncations: the episode ends at step {s}, before its last step {t - 1}")
    if not (term[-1] or trunc[-1]):
        raise Refused(f"{where}, fields terminations/truncations: the last step is neither terminated nor truncated (an unfinished episode)")
    is_first = np.zeros(t + 1, bool)
    is_first[0] = True
    is_last = np.zeros(t + 1, bool)
    is_last[-1] = True
    is_terminal = np.zeros(t + 1, bool)
    is_terminal[-1] = bool(term[-1])
    out = {
        obs_key_out: obs,
        "action": act,
        "reward": np.concatenate([[0.0], rewards]).astype(np.float32),
        "is_first": is_first,
        "is_last": is_last,
        "is_terminal": is_terminal,
    }
    infos = ep.get("infos") or {}
    if isinstance(infos, dict) and "success" in infos:
        success = np.asarray(infos["success"]).astype(bool).reshape(-1)
        if len(success) == t + 1:
            out["success"] = success
        elif len(success) == t:
            out["success"] = np.concatenate([[False], success])
        else:
            raise Refused(f"{where}, field infos/success: {len(success)} entries, but the episode has {t} steps")
    return out


def read(args):
    import h5py
    from minari.dataset.minari_storage import MinariStorage
    from minari.serialization import deserialize_space

    data = dataset_path(args.path)
    meta_path = data / "metadata.json"
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as e:
        raise Refused(f"{meta_path}: not JSON ({e})")
    if meta.get("data_format", "hdf5") != "hdf5":
        raise Refused(f"{meta_path}: data_format {meta.get('data_format')!r}: this import reads the hdf5 format")
    dataset_id = str(meta.get("dataset_id", ""))
    if ".." in dataset_id.split("/"):
        raise Refused(f"{meta_path}: dataset_id {dataset_id!r} holds '..'")
    for key in ("observation_space", "action_space"):
        if key not in meta:
            raise Refused(f"{meta_path}: no {key}")
    try:
        obs_space = deserialize_space(meta["observation_space"])
        action_space = deserialize_space(meta["action_space"])
    except Exception as e:
        raise Refused(f"{meta_path}: a space minari cannot read ({type(e).__name__}: {e})")
    obs_spec, obs_key = space_spec(obs_space, "observation_space")
    action_spec, _ = space_spec(action_space, "action_space")
    main = data / "main_data.hdf5"
    try:
        with h5py.File(main, "r") as f:
            names = [k for k in f.keys() if k.startswith("episode_")]
            for name in names:
                group = f[name]
                for field in ("observations", "actions", "rewards", "terminations", "truncations"):
                    if field not in group:
                        raise Refused(f"episode {name[len('episode_'):]} ({main}): no field {field}: tandem needs it to know how the episode ended")
    except OSError as e:
        raise Refused(f"{main}: cannot be read as HDF5 (truncated or damaged?): {e}")
    order = sorted(int(n[len("episode_"):]) for n in names)
    storage = MinariStorage.read(data)
    out = sys.stdout.buffer
    spec = {"obs": obs_spec, "action": action_spec, "id": dataset_id, "env_spec": meta.get("env_spec"), "episodes": len(order)}
    write_frame(out, {"spec": np.frombuffer(json.dumps(spec).encode(), dtype=np.uint8)})
    for i in order:
        try:
            (ep,) = list(storage.get_episodes([i]))
        except (OSError, KeyError, ValueError) as e:
            raise Refused(f"episode {i} ({main}): cannot be read: {type(e).__name__}: {e}")
        write_frame(out, from_minari(i, ep, obs_key, obs_spec, action_spec))
    out.write(struct.pack("<Q", 0))
    out.flush()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write")
    for k in ("root", "id", "obs", "action", "env", "dataset"):
        w.add_argument(f"--{k}", required=True)
    w.add_argument("--regime", default="")
    r = sub.add_parser("read")
    r.add_argument("--path", required=True)
    args = p.parse_args()
    try:
        write(args) if args.cmd == "write" else read(args)
    except Refused as e:
        print(f"minari: {e}", file=sys.stderr)
        sys.exit(2)
    except ImportError as e:
        print(f"minari: {e}: the Minari import and export need the venv's minari and h5py (deploy/bootstrap installs them)", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
