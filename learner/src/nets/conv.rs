//! 2-D convolution with "same" padding and the reference's `trunc_normal_in` init.
//!
//! `y = conv(x, W) + b`, `x [N, C_in, H, W]`, `W [C_out, C_in, k, k]`, `b [C_out]`, stride 1,
//! padding `k/2` (odd `k`), so `y [N, C_out, H, W]`. Fan-in `k·k·C_in`. The CNNs keep images
//! as `[N, H, W, C]` (channels last, as the reference) and call `forward_nhwc`, which libtorch's
//! CPU kernels run several times faster than the NCHW layout at these small channel counts.
//!
//! The decoder's stages are `conv(up₂(x))`: nearest-neighbour upsampling by 2, then this
//! convolution. `forward_up2_nhwc` computes exactly that without building `up₂(x)`. With
//! `k = 2r + 1` and `q = ⌈r/2⌉`, output pixel `2i + a` (phase `a ∈ {0, 1}`) sees upsampled
//! pixels `2i + a + d`, `d ∈ [−r, r]`, i.e. source pixels `i + ⌊(a + d)/2⌋ ∈ [i − q, i + q]`.
//! So each of the 4 output phases `(a, b)` is a `(2q+1)×(2q+1)` convolution of `x` itself with
//! `W_ab = A_a · W · A_bᵀ` (per channel pair), `A_a[t, j] = 1` iff `⌊(a + j − r)/2⌋ = t − q`.
//! One convolution with `4·C_out` output channels `(o, a, b)`, padding `q`, then interleaving
//! the phases, gives the same values (up to the float rounding of summing taps first) with
//! `4·(2q+1)² / (4·k²)` of the multiply-adds: 36 % for `k = 5`. The weight `W` stays the
//! parameter; `W_ab` is rebuilt (differentiably) on every call.
use super::linear::trunc_normal_in;
use tch::{nn, Tensor};

/// A stride-1, same-padded convolution.
#[derive(Debug)]
pub struct Conv2d {
    /// `W [C_out, C_in, k, k]`.
    pub weight: Tensor,
    /// `b [C_out]`.
    pub bias: Tensor,
}

impl Conv2d {
    /// `C_in → C_out` channels with an odd `kernel`; init scaled by `outscale`.
    pub fn new(path: nn::Path, input: i64, output: i64, kernel: i64, outscale: f64) -> Conv2d {
        assert!(kernel % 2 == 1, "Conv2d: same padding needs an odd kernel, got {kernel}");
        let shape = [output, input, kernel, kernel];
        let weight = trunc_normal_in(&path, "weight", &shape, input * kernel * kernel, outscale);
        let bias = path.zeros("bias", &[output]);
        Conv2d { weight, bias }
    }

    /// Maps `x [N, C_in, H, W]` to `[N, C_out, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let w = self.weight.size();
        let size = x.size();
        assert!(size.len() == 4 && size[1] == w[1], "Conv2d: expected [N, {}, H, W], got {size:?}", w[1]);
        let pad = w[2] / 2;
        x.conv2d(&self.weight, Some(&self.bias), [1, 1], [pad, pad], [1, 1], 1)
    }
}

impl Conv2d {
    /// Maps a channels-last `x [N, H, W, C_in]` to `[N, H, W, C_out]`.
    pub fn forward_nhwc(&self, x: &Tensor) -> Tensor {
        self.forward(&x.permute([0, 3, 1, 2])).permute([0, 2, 3, 1])
    }

    /// `forward_nhwc(up₂(x))` for a channels-last `x [N, H, W, C_in]`, giving
    /// `[N, 2H, 2W, C_out]` (see the module docs for the phase kernels).
    pub fn forward_up2_nhwc(&self, x: &Tensor) -> Tensor {
        let w = self.weight.size();
        let (o, i, k) = (w[0], w[1], w[2]);
        let size = x.size();
        assert!(size.len() == 4 && size[3] == i, "Conv2d: expected [N, H, W, {i}], got {size:?}");
        let (n, h, wd) = (size[0], size[1], size[2]);
        let phases = phase_taps(k, self.weight.device());
        let t = phases.size()[1];
        // W_ab[o, a, b, i, t, u] = Σ_jl A_a[t, j] · W[o, i, j, l] · A_b[u, l].
        let weight = Tensor::einsum("atj,oijl,bul->oabitu", &[&phases, &self.weight, &phases], None::<i64>).reshape([4 * o, i, t, t]);
        let bias = self.bias.unsqueeze(1).expand([o, 4], false).reshape([4 * o]);
        let q = t / 2;
        let y = x.permute([0, 3, 1, 2]).conv2d(&weight, Some(&bias), [1, 1], [q, q], [1, 1], 1);
        // [N, (o, a, b), H, W] → [N, H, a, W, b, o] → [N, 2H, 2W, o].
        y.view([n, o, 2, 2, h, wd]).permute([0, 4, 2, 5, 3, 1]).reshape([n, 2 * h, 2 * wd, o])
    }
}

/// `A [2, 2q+1, k]`: `A[a, t, j] = 1` iff tap `j` of a `k`-wide kernel over the upsampled image
/// reads source offset `t − q` at phase `a` (module docs).
fn phase_taps(k: i64, device: tch::Device) -> Tensor {
    let r = k / 2;
    let q = (r + 1) / 2;
    let t = 2 * q + 1;
    let mut a = vec![0f32; (2 * t * k) as usize];
    for phase in 0..2 {
        for j in 0..k {
            let source = (phase + j - r).div_euclid(2);
            a[((phase * t + source + q) * k + j) as usize] = 1.0;
        }
    }
    Tensor::from_slice(&a).view([2, t, k]).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// `forward_up2_nhwc` against the definition it replaces: repeat every pixel 2×2, then the
    /// same-padded convolution — values and the weight gradient, for k = 3, 5 and 7, on a grid
    /// whose edges exercise the zero padding.
    #[test]
    fn upsample_then_convolve_equals_the_phase_convolution() {
        tch::manual_seed(3);
        for k in [3, 5, 7] {
            let vs = nn::VarStore::new(Device::Cpu);
            let conv = Conv2d::new(vs.root() / "c", 3, 4, k, 1.0);
            let _ = conv.bias.set_requires_grad(false).uniform_(-1.0, 1.0).set_requires_grad(true);
            let x = Tensor::randn([2, 5, 3, 3], (Kind::Float, Device::Cpu));
            let up = x.view([2, 5, 1, 3, 1, 3]).expand([2, 5, 2, 3, 2, 3], false).reshape([2, 10, 6, 3]);
            let direct = conv.forward_nhwc(&up);
            let gd = tch::Tensor::run_backward(&[direct.square().sum(Kind::Float)], &[&conv.weight], false, false);
            let phased = conv.forward_up2_nhwc(&x);
            let gp = tch::Tensor::run_backward(&[phased.square().sum(Kind::Float)], &[&conv.weight], false, false);
            assert_eq!(phased.size(), vec![2, 10, 6, 4]);
            let err = (&phased - &direct).abs().max().double_value(&[]);
            let scale = direct.abs().max().double_value(&[]);
            assert!(err <= 1e-5 * scale, "k={k}: values differ by {err} (scale {scale})");
            let gerr = (&gp[0] - &gd[0]).abs().max().double_value(&[]);
            let gscale = gd[0].abs().max().double_value(&[]);
            assert!(gerr <= 1e-5 * gscale, "k={k}: weight gradients differ by {gerr} (scale {gscale})");
        }
    }
}
