//! 2-D convolution with "same" padding and the reference's `trunc_normal_in` init.
//!
//! `y = conv(x, W) + b`, `x [N, C_in, H, W]`, `W [C_out, C_in, k, k]`, `b [C_out]`, stride 1,
//! padding `k/2` (odd `k`), so `y [N, C_out, H, W]`. Fan-in `k·k·C_in`. The CNNs keep images
//! as `[N, H, W, C]` (channels last, as the reference) and call `forward_nhwc`, which libtorch's
//! CPU kernels run several times faster than the NCHW layout at these small channel counts.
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
}

