#!/usr/bin/env python3
"""Micro-benchmarks of two libtorch forms the learner picks between (issue 29), on the libtorch
our learner links (the venv's torch 2.11; its Python module needs `deploy/anchor/setup`).

- softmax over a short class axis: ATen's last-axis kernel against the same softmax over axis 0
  of the rows transposed to [K, rows] (`learner/src/nets/math.rs`, `over_classes`);
- the RSSM core's first block layer: the concatenated block input [h_k, x] (x repeated for every
  block) against the shared input taken apart (`BlockLinear::forward_shared` in
  `learner/src/nets/linear.rs`).

Prints one JSON object: milliseconds per call (forward without gradients, and forward plus
backward), medians of --repeats timings of --calls calls each, and the largest difference between
the two forms' values.

    .deps/venv/bin/python deploy/anchor/micro.py [--threads 2] [--repeats 5] [--calls 20]
"""
import argparse
import json
import platform
import statistics
import time

import torch


def per_call_ms(f, calls, repeats):
    for _ in range(3):
        f()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            f()
        times.append((time.perf_counter() - start) / calls * 1e3)
    return statistics.median(times)


def timed(form, x_inputs, weight, calls, repeats):
    with torch.no_grad():
        fwd = per_call_ms(form, calls, repeats)
    both = per_call_ms(lambda: (form() * weight).sum().backward(), calls, repeats)
    return {"forward_ms": round(fwd, 4), "forward_backward_ms": round(both, 4)}


def softmax_cases(calls, repeats):
    out = []
    for shape in [(128, 8, 4), (1024, 32, 4), (16384, 3), (1024, 32, 8), (1024, 32, 16), (2048, 255)]:
        k = shape[-1]
        x = torch.randn(shape, requires_grad=True)
        w = torch.randn(shape)
        last_axis = lambda: x.softmax(-1)
        across_rows = lambda: x.reshape(-1, k).t().softmax(0).t().reshape(shape)
        out.append({
            "shape": list(shape),
            "last_axis": timed(last_axis, [x], w, calls, repeats),
            "across_rows": timed(across_rows, [x], w, calls, repeats),
            "max_abs_difference": (last_axis() - across_rows()).abs().max().item(),
        })
    return out


def block_cases(calls, repeats):
    out = []
    # (rows, blocks, own, shared, out per block): tiny, size1m and size12m imagination starts.
    for name, (n, g, a, c, o) in {"tiny": (128, 8, 8, 96, 8), "size1m": (1024, 8, 64, 192, 64), "size12m": (1024, 16, 128, 768, 128)}.items():
        weight = torch.randn(g, a + c, o, requires_grad=True)
        bias = torch.randn(g * o, requires_grad=True)
        own = torch.randn(n, g, a, requires_grad=True)
        shared = torch.randn(n, c, requires_grad=True)

        def concatenated():
            x = torch.cat([own, shared.unsqueeze(1).expand(n, g, c)], -1)
            return torch.baddbmm(bias.view(g, 1, o), x.transpose(0, 1), weight).transpose(0, 1).reshape(n, g * o)

        def apart():
            w_shared = weight.narrow(1, a, c).permute(1, 0, 2).reshape(c, g * o)
            y = torch.addmm(bias, shared, w_shared).view(n, g, o).transpose(0, 1)
            return torch.baddbmm(y, own.transpose(0, 1), weight.narrow(1, 0, a)).transpose(0, 1).reshape(n, g * o)

        w = torch.randn(n, g * o)
        out.append({
            "preset": name,
            "rows_blocks_own_shared_out": [n, g, a, c, o],
            "concatenated": timed(concatenated, [], w, calls, repeats),
            "shared_apart": timed(apart, [], w, calls, repeats),
            "max_abs_difference": (concatenated() - apart()).abs().max().item(),
        })
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--calls", type=int, default=20)
    args = p.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    print(json.dumps({
        "cpu": cpu,
        "threads": args.threads,
        "torch": torch.__version__,
        "softmax": softmax_cases(args.calls, args.repeats),
        "block_linear": block_cases(args.calls, args.repeats),
    }, indent=1))


if __name__ == "__main__":
    main()
