"""Golden numbers for learner/src/nets/heads.rs::two_hot_bins_prediction_and_loss_match_the_reference.

The 2024 DreamerV3 reference's `symexp_twohot` head (danijar/dreamerv3, embodied/jax/heads.py and
outs.py TwoHot), restated with numpy in float32: bins symexp(linspace(-20, 0, 128)) mirrored to
255, the prediction as the symmetric weighted sum of the bins, the loss as the cross-entropy of
the target's two-hot encoding between its raw-valued neighbours.

    .deps/venv/bin/python learner/reference/twohot_golden.py
"""
import numpy as np

f32 = np.float32


def symexp(x):
    return np.sign(x) * np.expm1(np.abs(x))


half = symexp(np.linspace(-20, 0, 128, dtype=f32)).astype(f32)
bins = np.concatenate([half, -half[:-1][::-1]]).astype(f32)
k = np.arange(255, dtype=f32)
logits = (np.sin(k * f32(0.37)) * f32(3.0) - np.abs(k - f32(127)) * f32(0.2)).astype(f32)
logits[140] += f32(6.0)  # mass near a bin above zero
probs = np.exp(logits - logits.max())
probs = (probs / probs.sum()).astype(f32)
m = 127
pred = (probs[m] * bins[m]) + ((probs[:m] * bins[:m])[::-1] + probs[m + 1:] * bins[m + 1:]).sum()


def loss(target):
    target = f32(target)
    below = min(max(int((bins <= target).sum()) - 1, 0), 254)
    above = min(max(255 - int((bins > target).sum()), 0), 254)
    if below == above:
        w_below, w_above = 1.0, 0.0
    else:
        d_below, d_above = abs(bins[below] - target), abs(bins[above] - target)
        w_below, w_above = d_above / (d_below + d_above), d_below / (d_below + d_above)
    twohot = np.zeros(255, f32)
    twohot[below] += w_below
    twohot[above] += w_above
    log_probs = logits - (np.log(np.exp(logits - logits.max()).sum()) + logits.max())
    return float(-(twohot * log_probs).sum())


print("bins[126..129]", bins[126:130].tolist(), "bins[0]", bins[0], "bins[140]", bins[140])
print("pred", repr(float(pred)))
for y in [0.0, 0.5, -3.2, 1234.5, 1e9]:
    print("loss", y, repr(loss(y)))
