#!/usr/bin/env python3
"""Seconds per train step of the anchor, NM512/r2dreamer's DreamerV3 agent, on the input that
`learner bench` times ours on: a batch of 16 sequences x 64 steps of a 64x64x3 u8 image and a
7-dim f32 vector, 6-dim continuous actions.

One train step is one call of r2dreamer's own `Dreamer.update` (world model, 15-step imagination,
actor and critic losses, one backward pass, AGC clipping, the LaProp step and the slow-critic
update), on random data handed over by a stand-in for its replay buffer. The agent is built by
r2dreamer's own classes from its own model YAML (configs/model/_base_.yaml and the size12M
overlay), read here by a small loader so hydra/omegaconf are not needed, with the network sizes set
to our preset's. r2dreamer's env, replay and logging machinery is never imported.

Prints one JSON line on stdout (r2dreamer's own prints go to stderr): the median over the measured
steps after one warm-up step, every measured step, parameter counts, the settings in which this
run departs from r2dreamer's shipped defaults, and what differs from our learner's train step.

  python deploy/anchor/bench.py --src .deps/r2dreamer-546e4fa --preset size1m --device cpu \
      --steps 3 --threads 2
"""
import argparse
import contextlib
import copy
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import time
import types

PINNED_COMMIT = "546e4fab8146ea4b14e1d7726bbc1a8a1d50322f"

# The bench input of learner/src/bench.rs (REFERENCE_INPUT).
BATCH, LENGTH, IMAGE, VECTOR, ACTION = 16, 64, (64, 64, 3), 7, 6

# Our presets (learner/src/preset.rs): the fields that differ between them ...
PRESETS = {
    "size1m": dict(deter=512, hidden=64, stoch=32, classes=4, depth=4, units=64),
    "size12m": dict(deter=2048, hidden=256, stoch=32, classes=16, depth=16, units=256),
}
# ... and those every preset shares (Preset::base), with their loss scales (LossScales::default).
SHARED = dict(
    blocks=8, unimix=0.01, free_nats=1.0, img_layers=2, obs_layers=1, dyn_layers=1,
    mults=[2, 3, 4, 4], kernel=5, enc_layers=3, dec_layers=3, dec_bspace=8, rew_layers=1,
    con_layers=1, policy_layers=3, value_layers=3, bins=255, imag_length=15, horizon=333,
    scale_rec=1.0, scale_rew=1.0, scale_con=1.0, scale_dyn=1.0, scale_rep=0.1,
    scale_policy=1.0, scale_value=1.0, scale_repval=0.3,
)
# Where each of our fields lives in r2dreamer's resolved model config.
WHERE = dict(
    deter=["rssm.deter"], hidden=["rssm.hidden"], stoch=["rssm.stoch"], classes=["rssm.discrete"],
    depth=["encoder.cnn.depth", "decoder.cnn.depth"],
    units=["encoder.mlp.units", "decoder.mlp.units", "decoder.cnn.units", "reward.units",
           "cont.units", "actor.units", "critic.units"],
    blocks=["rssm.blocks"], unimix=["rssm.unimix_ratio"], free_nats=["kl_free"],
    img_layers=["rssm.img_layers"], obs_layers=["rssm.obs_layers"], dyn_layers=["rssm.dyn_layers"],
    mults=["encoder.cnn.mults", "decoder.cnn.mults"],
    kernel=["encoder.cnn.kernel_size", "decoder.cnn.kernel_size"],
    enc_layers=["encoder.mlp.layers"], dec_layers=["decoder.mlp.layers"],
    dec_bspace=["decoder.cnn.bspace"], rew_layers=["reward.layers"], con_layers=["cont.layers"],
    policy_layers=["actor.layers"], value_layers=["critic.layers"],
    bins=["reward.dist.bin_num", "critic.dist.bin_num", "reward.shape.0", "critic.shape.0"],
    imag_length=["imag_horizon"], horizon=["horizon"],
    scale_rec=["loss_scales.recon"], scale_rew=["loss_scales.rew"], scale_con=["loss_scales.con"],
    scale_dyn=["loss_scales.dyn"], scale_rep=["loss_scales.rep"],
    scale_policy=["loss_scales.policy"], scale_value=["loss_scales.value"],
    scale_repval=["loss_scales.repval"],
)
# The r2dreamer model keys our preset sets (for size1m, which r2dreamer does not ship).
OVERRIDES = dict(deter="deter", hidden="hidden", classes="discrete", depth="depth", units="units")

# What differs from our learner's train step, whatever the settings.
STRUCTURAL = [
    "imagination: r2dreamer steps the RSSM imag_horizon+1 = 16 times per start (the 16th state is "
    "unused), ours 15; both give 16 states and 16 actions",
    "ours also trains its policy-input autoencoder (paper App. A.8: MLP F->units->32->units->F on "
    "the B*T posterior states) in the same step; the anchor has none",
    "discount: ours folds 1-1/H into the continue target (contdisc); r2dreamer predicts 1-terminal "
    "and multiplies by 1-1/H (same shapes and cost)",
    "r2dreamer's update writes the B*T posterior latents back into its replay buffer; with no buffer "
    "here that write is not timed",
    "ours copies its metrics to the host inside the timed step; r2dreamer's update returns them as "
    "tensors (on CUDA the clock is read after a synchronize)",
]


# --- a loader for the YAML subset r2dreamer's model configs use -----------------------------------
class Node(dict):
    """A dict with attribute access: what r2dreamer's classes read from omegaconf's DictConfig."""

    def __getattr__(self, key):
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None

    def __setattr__(self, key, value):
        self[key] = value


_INT = re.compile(r"[-+]?\d+$")
_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")  # like omegaconf: 3e-4 is a float


def _scalar(text):
    if text.startswith("[") and text.endswith("]"):
        return [_scalar(t.strip()) for t in text[1:-1].split(",") if t.strip()]
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    if text in ("null", "~"):
        return None
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    if _INT.match(text):
        return int(text)
    if _FLOAT.match(text):
        return float(text)
    return text


def _strip_comment(line):
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def load_yaml(path):
    """Block mappings, block lists of scalars, flow lists, quoted and plain scalars, comments."""
    lines = []
    with open(path) as f:
        for raw in f:
            line = _strip_comment(raw.rstrip("\n"))
            if line.strip():
                lines.append((len(line) - len(line.lstrip(" ")), line.strip()))

    def block(i, indent):
        if lines[i][1].startswith("- "):
            items = []
            while i < len(lines) and lines[i][0] == indent and lines[i][1].startswith("- "):
                items.append(_scalar(lines[i][1][2:].strip()))
                i += 1
            return items, i
        node = Node()
        while i < len(lines) and lines[i][0] == indent:
            key, sep, rest = lines[i][1].partition(":")
            if not sep:
                raise ValueError(f"{path}: cannot read {lines[i][1]!r}")
            rest = rest.strip()
            i += 1
            if rest:
                node[key.strip()] = _scalar(rest)
            elif i < len(lines) and lines[i][0] > indent:
                node[key.strip()], i = block(i, lines[i][0])
            else:
                node[key.strip()] = None
        if i < len(lines) and lines[i][0] > indent:
            raise ValueError(f"{path}: unexpected indentation at {lines[i][1]!r}")
        return node, i

    return block(0, lines[0][0])[0] if lines else Node()


def merge(base, over):
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else copy.deepcopy(value)
    return out


def lookup(root, path):
    node = root
    for part in path.split("."):
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def resolve(node, root):
    """omegaconf-style absolute interpolation: "${model.deter}" is root.model.deter."""
    if isinstance(node, dict):
        return Node({k: resolve(v, root) for k, v in node.items()})
    if isinstance(node, list):
        return [resolve(v, root) for v in node]
    if isinstance(node, str) and "${" in node:
        whole = re.fullmatch(r"\$\{([^}]+)\}", node)
        if whole:
            return resolve(lookup(root, whole.group(1)), root)
        return re.sub(r"\$\{([^}]+)\}", lambda m: str(resolve(lookup(root, m.group(1)), root)), node)
    return node


def model_config(src, preset, device, rep_loss, compile_):
    """r2dreamer's model config as hydra would compose it (model=size12M), our sizes on top."""
    base = load_yaml(os.path.join(src, "configs", "model", "_base_.yaml"))
    overlay = load_yaml(os.path.join(src, "configs", "model", "size12M.yaml"))
    overlay.pop("defaults", None)
    model = merge(base, overlay)
    ours = PRESETS[preset]
    overrides = {}
    for field, key in OVERRIDES.items():
        if model.get(key) != ours[field]:
            overrides[key] = [model.get(key), ours[field]]
            model[key] = ours[field]
    model["rssm"]["stoch"] = ours["stoch"]
    model["rep_loss"] = rep_loss
    model["compile"] = compile_
    keys = Node(mlp_keys="^vector$", cnn_keys="^image$")
    root = Node(device=device, model=model, env=Node(encoder=keys, decoder=copy.deepcopy(keys)))
    return resolve(root, root).model, overrides


def mismatches(cfg, preset):
    """Each of our preset's fields that r2dreamer's resolved config does not match."""
    ours = dict(SHARED, **PRESETS[preset])
    out = []
    for field, paths in WHERE.items():
        for path in paths:
            theirs = lookup(cfg, path)
            if theirs != ours[field]:  # 333 == 333.0, as python compares numbers
                out.append(f"{field}: ours {ours[field]!r}, r2dreamer {path} = {theirs!r}")
    return out


# --- stand-ins for imports the model does not need -------------------------------------------------
def stub_missing(forced):
    """Imports r2dreamer's module-level dependencies that only its logging/replay use; where one is
    missing (or named in `forced`), puts a minimal stand-in in sys.modules. Returns the stubbed."""
    stubbed = []
    try:
        if "tensorboard" in forced:
            raise ImportError
        import torch.utils.tensorboard  # noqa: F401  (tools.py: `from torch.utils.tensorboard import SummaryWriter`)
    except ImportError:
        mod = types.ModuleType("torch.utils.tensorboard")

        class SummaryWriter:  # only r2dreamer's Logger makes one; the bench never does
            def __init__(self, *args, **kwargs):
                raise RuntimeError("tensorboard is stubbed out by deploy/anchor/bench.py")

        mod.SummaryWriter = SummaryWriter
        sys.modules["torch.utils.tensorboard"] = mod
        stubbed.append("tensorboard")
    try:
        if "tensordict" in forced:
            raise ImportError
        import tensordict  # noqa: F401  (dreamer.py: `from tensordict import TensorDict`)
    except ImportError:
        mod = types.ModuleType("tensordict")

        class TensorDict(dict):  # what update() reads of its batch: keys, item set, .shape
            def __init__(self, source, batch_size, device=None):
                super().__init__(source)
                import torch
                self.batch_size = self.shape = torch.Size(batch_size)

        mod.TensorDict = TensorDict
        sys.modules["tensordict"] = mod
        stubbed.append("tensordict")
    return stubbed


class RandomReplay:
    """What Dreamer.update asks of r2dreamer's Buffer: sample() -> (data, index, initial); update()."""

    def __init__(self, tensors, initial, tensordict_cls):
        self.tensors, self.initial, self.td = tensors, initial, tensordict_cls

    def sample(self):
        # A fresh TensorDict each time: update() replaces data["image"] by its float version.
        return self.td(dict(self.tensors), batch_size=(BATCH, LENGTH)), None, self.initial

    def update(self, index, stoch, deter):
        pass


def random_batch(torch, device):
    """Like learner/src/bench.rs RawBatch::random: u8 image, uniform [-1, 1) vector, action and
    reward; each sequence starts an episode (is_first at t = 0) and is cut at its end (is_last)."""
    g = torch.Generator().manual_seed(1)
    u = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1
    flag = lambda at: (torch.arange(LENGTH) == at).expand(BATCH, LENGTH).unsqueeze(-1).contiguous()
    batch = {
        "image": torch.randint(0, 256, (BATCH, LENGTH, *IMAGE), generator=g, dtype=torch.uint8),
        "vector": u(BATCH, LENGTH, VECTOR),
        "action": u(BATCH, LENGTH, ACTION),  # r2dreamer's "action" at t is the one before obs t
        "reward": u(BATCH, LENGTH, 1),
        "is_first": flag(0),
        "is_last": flag(LENGTH - 1),
        "is_terminal": torch.zeros(BATCH, LENGTH, 1, dtype=torch.bool),
    }
    return {k: v.to(device) for k, v in batch.items()}


def commit_of(src):
    try:
        return subprocess.run(["git", "-C", src, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def count(params):
    return sum(p.numel() for p in params)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--src", required=True, help="r2dreamer checkout (deploy/anchor/fetch prints it)")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="size1m")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--steps", type=int, default=3, help="measured train steps, after one warm-up step")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--rep-loss", default="dreamer", choices=["dreamer", "r2dreamer", "infonce", "dreamerpro"],
                    help="dreamer (default) = DreamerV3's decoder reconstruction, as ours; r2dreamer's own default is r2dreamer")
    ap.add_argument("--amp", action="store_true", help="keep r2dreamer's float16 autocast + GradScaler (default: float32, as ours)")
    ap.add_argument("--compile", action="store_true", help="keep r2dreamer's torch.compile(mode='reduce-overhead') (default: eager, as ours)")
    ap.add_argument("--matmul-precision", default="highest", choices=["highest", "high", "medium"],
                    help="torch.set_float32_matmul_precision (default highest, libtorch's default as in ours; r2dreamer's train.py sets high)")
    ap.add_argument("--stub", action="append", default=[], choices=["tensorboard", "tensordict"],
                    help="use the stand-in even if the package is installed (to test the no-network path)")
    args = ap.parse_args()
    if args.steps < 1:
        ap.error("--steps must be at least 1")
    src = os.path.abspath(args.src)
    if not os.path.isfile(os.path.join(src, "dreamer.py")):
        ap.error(f"--src {src}: no dreamer.py there (run deploy/anchor/fetch)")

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_float32_matmul_precision(args.matmul_precision)
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("bench.py: --device cuda, but torch sees no CUDA device")
    device = "cuda:0" if args.device == "cuda" else "cpu"
    torch.manual_seed(0)

    stubbed = stub_missing(set(args.stub))
    sys.path.insert(0, src)
    real_stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):  # r2dreamer prints its parameter counts
        import dreamer as r2dreamer
        from tensordict import TensorDict

        if not args.amp:
            # update() wraps the loss in `autocast(device_type, dtype=torch.float16)`: made a no-op.
            r2dreamer.autocast = lambda *a, **k: contextlib.nullcontext()
        cfg, overrides = model_config(src, args.preset, device, args.rep_loss, args.compile)
        found = mismatches(cfg, args.preset)
        obs_space = types.SimpleNamespace(spaces={
            "image": types.SimpleNamespace(shape=IMAGE),
            "vector": types.SimpleNamespace(shape=(VECTOR,)),
        })
        act_space = types.SimpleNamespace(shape=(ACTION,))  # continuous: no .n, no .discrete
        agent = r2dreamer.Dreamer(cfg, obs_space, act_space).to(device)  # as train.py builds it
        if not args.amp:
            agent._scaler = torch.amp.GradScaler(enabled=False)
        replay = RandomReplay(random_batch(torch, device), agent.rssm.initial(BATCH), TensorDict)

        def sync():
            if args.device == "cuda":
                torch.cuda.synchronize()

        times = []
        for _ in range(args.steps + 1):
            sync()
            t0 = time.perf_counter()
            agent.update(replay)
            sync()
            times.append(time.perf_counter() - t0)

    named = agent._named_params
    wm_parts = {}
    for name, p in named.items():
        module = name.split(".", 1)[0]
        if module not in ("actor", "value"):
            wm_parts[module] = wm_parts.get(module, 0) + p.numel()
    params = {
        "world_model": sum(wm_parts.values()),
        "actor": count(agent.actor.parameters()),
        "critic": count(agent.value.parameters()),
        "slow_critic": count(agent._slow_value.parameters()),
        "optimized_total": count(named.values()),
        "world_model_parts": wm_parts,
    }
    commit = commit_of(src)
    if args.preset == "size1m":
        found.insert(0, "size1m: r2dreamer ships no size1m model config (its smallest is size12M); built as its "
                        "size12M overlay with " + ", ".join(f"{k} {v[0]} -> {v[1]}" for k, v in overrides.items()))
    deviations = ["no env, replay buffer, logger or hydra: r2dreamer's Dreamer.update on a stand-in buffer of random data"]
    if args.rep_loss != "r2dreamer":
        deviations.append(f"rep_loss={args.rep_loss} (r2dreamer's default: r2dreamer, decoder-free)")
    if not args.amp:
        deviations.append("float32 (r2dreamer's update: float16 autocast + GradScaler)")
    if not args.compile:
        deviations.append("eager (r2dreamer's default: torch.compile(_cal_grad, mode='reduce-overhead'))")
    if args.matmul_precision != "high":
        deviations.append(f"float32 matmul precision {args.matmul_precision} (r2dreamer's train.py: high, TF32 on CUDA)")
    report = {
        "anchor": "NM512/r2dreamer",
        "commit": commit,
        "pinned_commit": PINNED_COMMIT,
        "preset": args.preset,
        "device": args.device,
        "device_name": torch.cuda.get_device_name(0) if args.device == "cuda" else cpu_model(),
        "threads": torch.get_num_threads(),
        "steps": args.steps,
        "warmup_steps": 1,
        "train_step_s": statistics.median(times[1:]),
        "all_s": times[1:],
        "warmup_s": times[0],
        "params": params,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "input": {"batch": BATCH, "length": LENGTH, "image": list(IMAGE), "vector": VECTOR,
                  "action": f"continuous {ACTION}", "dtype": "float16 autocast" if args.amp else "f32"},
        "settings": {"rep_loss": args.rep_loss, "amp": args.amp, "compile": args.compile,
                     "matmul_precision": args.matmul_precision, "overrides": overrides},
        "malloc_env": {k: os.environ[k] for k in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES") if k in os.environ},
        "stubbed": stubbed,
        "mismatches": found + STRUCTURAL,
        "deviations_from_r2dreamer_defaults": deviations,
    }
    if commit != PINNED_COMMIT:
        report["mismatches"].insert(0, f"checkout is at {commit}, not the pinned {PINNED_COMMIT}")
    print(json.dumps(report), file=real_stdout, flush=True)


if __name__ == "__main__":
    main()
