"""A learner's metrics.jsonl on the Python side: the schema of its four line kinds, a reader that
checks it, and a command line for the two-language test (tests/tests/schema.rs).

The Rust types are proto::files::MetricsLine (proto/src/files/metrics.rs) and the key table is in
docs/ARCHITECTURE.md; this module states the same schema for Python readers (report.py,
claims.py, alpha.py, plot_regimes.py). JSON has no NaN: the learner writes a NaN as null, and a
null measurement here reads as NaN too.

    python3 deploy/metrics.py check FILE        every line against the schema; exit 1 naming the
                                                 first line and key that break it
    python3 deploy/metrics.py copy IN OUT       IN's lines, checked, read and written again
    python3 deploy/metrics.py sample OUT        one line of each kind (and of each optional group)
"""
import json
import math
import sys
from pathlib import Path

INT, NUM, STR, BOOL = "integer", "number", "string", "boolean"

# Required keys per kind; a type ending in "?" may also be null.
KINDS = {
    "episode": {"env_steps": INT, "updates": INT, "return": NUM, "length": INT},
    "train": {"env_steps": INT, "updates": INT, "seconds": NUM},
    "eval": {
        "env_steps": INT, "updates": INT, "episodes": INT, "return_mean": NUM, "return_std": NUM,
        "length_mean": NUM, "seconds": NUM, "eval_seconds": NUM, "metric_episodes": INT,
        "window_steps": INT, "ood_ratio": NUM + "?", "value": NUM, "mc_return": NUM, "value_error": NUM,
    },
    "check": {
        "env_steps": INT, "updates": INT, "seconds": NUM, "decided_by": STR,
        "offline_threshold": NUM + "?", "collect": BOOL, "held_leases": INT,
    },
}

# Groups of keys a line holds all or none of.
GROUPS = {
    "collections": {"self_generated_steps": INT, "self_generated_actions": INT, "collections": INT, "self_generated_pct": NUM + "?"},
    "imagination": {
        "imag_ratio": NUM + "?", "imag_ratio_full": NUM + "?", "imag_ratio_replay": NUM + "?",
        "imag_pae_h_policy": NUM, "imag_pae_policy": NUM, "imag_pae_h_open_loop": NUM,
        "imag_pae_open_loop": NUM, "imag_pae_h_replay": NUM, "imag_pae_replay": NUM,
        "imag_starts": INT, "imag_seconds": NUM,
    },
    "decision": {"ood_threshold": NUM + "?", "collect": BOOL},
}

# Per kind: the groups it must hold, those it may hold, single optional keys, and which other
# keys it takes (numbers only): the train line's means, the eval line's losses by prefix.
REQUIRED_GROUPS = {"check": ["collections"]}
# An eval line of a learner from before the collection counts has none of them.
OPTIONAL_GROUPS = {"eval": ["collections", "imagination", "decision"], "check": ["imagination"]}
OPTIONAL = {"eval": {"success_rate": NUM, "decided_by": STR}}
OPEN = {"train": ("",), "eval": ("eval_", "train_")}


class SchemaError(ValueError):
    pass


def _is(value, kind):
    nullable = kind.endswith("?")
    kind = kind.rstrip("?")
    if value is None:
        # A NaN measurement is written as null.
        return nullable or kind == NUM
    if kind == INT:
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0
    if kind == NUM:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == STR:
        return isinstance(value, str)
    return isinstance(value, bool)


def check(line):
    """Raises SchemaError naming the key when `line` (a dict) is not a metrics line."""
    kind = line.get("kind")
    if kind not in KINDS:
        raise SchemaError(f"kind {kind!r} is none of {sorted(KINDS)}")
    expected = dict(KINDS[kind])
    for group in REQUIRED_GROUPS.get(kind, []):
        expected.update(GROUPS[group])
    for group in OPTIONAL_GROUPS.get(kind, []):
        keys = GROUPS[group]
        present = [k for k in keys if k in line and k not in expected]
        if present and len(present) < len(keys):
            missing = sorted(set(keys) - set(present))
            raise SchemaError(f"{kind} line has part of the {group} keys: {missing} missing")
        if present:
            expected.update(keys)
    for key, want in expected.items():
        if key not in line:
            raise SchemaError(f"{kind} line lacks {key!r}")
        if not _is(line[key], want):
            raise SchemaError(f"{kind} line's {key!r} is {line[key]!r}; the schema wants {want}")
    for key, value in line.items():
        if key == "kind" or key in expected:
            continue
        if key in OPTIONAL.get(kind, {}):
            if not _is(value, OPTIONAL[kind][key]):
                raise SchemaError(f"{kind} line's {key!r} is {value!r}; the schema wants {OPTIONAL[kind][key]}")
        elif any(key.startswith(p) for p in OPEN.get(kind, ())):
            if not _is(value, NUM):
                raise SchemaError(f"{kind} line's {key!r} is {value!r}; the schema wants {NUM}")
        else:
            raise SchemaError(f"{kind} line has a key the schema does not know: {key!r}")
    return line


def _nan(line):
    return {k: (math.nan if v is None and k not in _NULLABLE else v) for k, v in line.items()}


_NULLABLE = {k for table in [*KINDS.values(), *GROUPS.values()] for k, t in table.items() if t.endswith("?")}


def read(path, kind=None, strict=False, nan=True):
    """The lines of metrics.jsonl `path` (of `kind` only, if given), nulls of measurements as NaN
    (left as None without `nan`). As the Rust readers do, a line that is not JSON (cut short by a
    crash) is skipped, and so is one of a kind this version does not know; with `strict`, any line
    off the schema raises."""
    out = []
    for n, text in enumerate(Path(path).read_text().splitlines(), 1):
        try:
            line = json.loads(text)
        except json.JSONDecodeError:
            if strict:
                raise SchemaError(f"{path}:{n}: not JSON")
            continue
        try:
            check(line)
        except SchemaError as e:
            if strict:
                raise SchemaError(f"{path}:{n}: {e}") from None
            continue
        if kind is None or line["kind"] == kind:
            out.append(_nan(line) if nan else line)
    return out


def sample():
    """One line of each kind, and of each optional group, as a learner would write them."""
    collections = {"self_generated_steps": 40, "self_generated_actions": 38, "collections": 1, "self_generated_pct": 2.5}
    imagination = {
        "imag_ratio": 1.25, "imag_ratio_full": None, "imag_ratio_replay": 0.75, "imag_pae_h_policy": 0.5,
        "imag_pae_policy": 0.625, "imag_pae_h_open_loop": 0.4, "imag_pae_open_loop": 0.5,
        "imag_pae_h_replay": 0.125, "imag_pae_replay": 0.25, "imag_starts": 64, "imag_seconds": 0.0625,
    }
    evaluation = {
        "kind": "eval", "env_steps": 5000, "updates": 312, "episodes": 10, "return_mean": 0.5, "return_std": 0.25,
        "length_mean": 12.0, "seconds": 30.5, "eval_seconds": 1.5, "metric_episodes": 10, "window_steps": 16,
        "ood_ratio": 1.125, "value": 0.75, "mc_return": 0.5, "value_error": 0.25, "eval_wm": 2.0,
        "eval_wm/rew": 0.5, "train_wm": 1.75, **collections,
    }
    return [
        {"kind": "episode", "env_steps": 12, "updates": 0, "return": 1.0, "length": 12},
        {"kind": "train", "env_steps": 320, "updates": 20, "seconds": 4.25, "loss/model": 3.5, "opt/grad_norm": 12.0},
        evaluation,
        {**evaluation, "success_rate": 0.3, **imagination, "ood_threshold": None, "collect": True, "decided_by": "ood_ratio"},
        {
            "kind": "check", "env_steps": 900, "updates": 56, "seconds": 9.5, "decided_by": "imag_ratio",
            "offline_threshold": 1.3, "collect": False, "held_leases": 0, **collections, **imagination,
        },
    ]


def main(argv):
    if len(argv) == 2 and argv[0] == "check":
        lines = read(argv[1], strict=True)
        kinds = sorted({l["kind"] for l in lines})
        print(json.dumps({"lines": len(lines), "kinds": kinds}))
    elif len(argv) == 3 and argv[0] == "copy":
        # Nulls stay null, so what is written back is what was read.
        lines = read(argv[1], strict=True, nan=False)
        Path(argv[2]).write_text("".join(json.dumps(l) + "\n" for l in lines))
    elif len(argv) == 2 and argv[0] == "sample":
        lines = [check(l) for l in sample()]
        Path(argv[1]).write_text("".join(json.dumps(l) + "\n" for l in lines))
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except SchemaError as e:
        sys.exit(f"metrics.py: {e}")
    except OSError as e:
        sys.exit(f"metrics.py: cannot read or write {e.filename}: {e.strerror}")
