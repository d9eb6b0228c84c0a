//! RMSNorm with a learned scale, as DreamerV3's reference `Norm('rms')`.
//!
//! `y = x · rsqrt(mean(x²) + ε) · g` over one axis of size `n`, ε = 1e-4, `g [n]` initialised to
//! ones; computed in f32 and cast back to the input's kind.
//!
//! Every norm of DreamerV3 feeds a SiLU: [`RmsNorm::forward_silu`] computes both, on f32 CPU
//! tensors as one fused libtorch autograd function (`csrc/fused.cpp`: two kernels forward and
//! one autograd node of three backward, against seven kernels and seven nodes eager), elsewhere
//! (CUDA, other kinds) as the eager composition.
use tch::{nn, Device, Kind, Tensor};

mod ffi {
    use torch_sys::C_tensor;
    extern "C" {
        pub fn tandem_rms_silu(x: *const C_tensor, g: *const C_tensor, eps: f64) -> *mut C_tensor;
        pub fn tandem_last_error() -> *const std::ffi::c_char;
    }
}

/// `silu(x · rsqrt(mean(x²) + eps) · g)` over the last axis by the fused kernel; `x` and `g`
/// f32 on the CPU. An error is the kernel's message (a shape or kind it refuses).
pub fn fused_rms_silu(x: &Tensor, g: &Tensor, eps: f64) -> Result<Tensor, tch::TchError> {
    // SAFETY: both pointers are live tensors for the call; the kernel returns a new tensor that
    // the returned `Tensor` owns, or null with its message kept in a thread-local.
    unsafe {
        let out = ffi::tandem_rms_silu(x.as_ptr(), g.as_ptr(), eps);
        if out.is_null() {
            let msg = std::ffi::CStr::from_ptr(ffi::tandem_last_error()).to_string_lossy().into_owned();
            return Err(tch::TchError::Torch(msg));
        }
        Ok(Tensor::from_ptr(out))
    }
}

/// RMSNorm over the last axis (the channel axis of a channels-last image).
#[derive(Debug)]
pub struct RmsNorm {
    /// Learned per-feature gain `g [n]`.
    pub scale: Tensor,
    /// Added to the mean square before the reciprocal square root.
    pub eps: f64,
}

impl RmsNorm {
    /// A norm over `n` features with the reference's ε = 1e-4; the gain is `path / "scale"`.
    pub fn new(path: nn::Path, n: i64) -> RmsNorm {
        RmsNorm { scale: path.ones("scale", &[n]), eps: 1e-4 }
    }

    /// Normalises `x [.., n]` over its last axis.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let n = self.scale.size()[0];
        let size = x.size();
        assert_eq!(size.last().copied(), Some(n), "RmsNorm: expected [.., {n}], got {size:?}");
        let kind = x.kind();
        let x = x.to_kind(Kind::Float);
        let mean2 = x.square().mean_dim(-1, true, Kind::Float);
        (x * (mean2 + self.eps).rsqrt() * &self.scale).to_kind(kind)
    }

    /// `silu(self.forward(x))`, fused where it can be (module header).
    pub fn forward_silu(&self, x: &Tensor) -> Tensor {
        if x.kind() == Kind::Float && x.device() == Device::Cpu && self.scale.device() == Device::Cpu && x.dim() >= 1 {
            if let Ok(y) = fused_rms_silu(x, &self.scale, self.eps) {
                return y;
            }
        }
        self.forward(x).silu()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn rms_norm_divides_by_the_root_mean_square() {
        // x = [3, 4]: mean(x²) = (9 + 16)/2 = 12.5; y = x / sqrt(12.5 + 1e-4)
        //   = [0.848525..., 1.131367...] with the gain at its initial value 1.
        let vs = nn::VarStore::new(Device::Cpu);
        let norm = RmsNorm::new(vs.root() / "n", 2);
        let y = norm.forward(&Tensor::from_slice(&[3.0f32, 4.0]));
        let y = Vec::<f64>::try_from(y.to_kind(Kind::Double)).unwrap();
        let r = (12.5f64 + 1e-4).sqrt();
        assert!((y[0] - 3.0 / r).abs() < 1e-6 && (y[1] - 4.0 / r).abs() < 1e-6, "{y:?}");
    }

    #[test]
    fn the_fused_norm_and_silu_equal_the_eager_composition_within_rounding_values_and_gradients() {
        // Widths below, at and off the kernel's 8-lane blocks, a 3-D input, a transposed
        // (non-contiguous) input and rows large enough to be split over threads; the gain away
        // from 1 and the inputs of mixed scale, so every term of the backward counts.
        tch::manual_seed(3);
        let flat = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
        let close = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what}: lengths");
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() <= 2e-6 * (scale + y.abs()) + 1e-8, "{what}[{i}]: fused {x} against eager {y}");
            }
        };
        for shape in [vec![128, 32], vec![5, 7, 13], vec![64, 600], vec![4096, 64], vec![16, 8]] {
            let n = *shape.last().unwrap();
            let vs = nn::VarStore::new(Device::Cpu);
            let norm = RmsNorm::new(vs.root() / "n", n);
            tch::no_grad(|| norm.scale.shallow_clone().copy_(&(Tensor::rand([n], (Kind::Float, Device::Cpu)) * 2.0 + 0.1)));
            let x = (Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu)) * Tensor::rand(shape.as_slice(), (Kind::Float, Device::Cpu)) * 3.0)
                .set_requires_grad(true);
            let fused = fused_rms_silu(&x, &norm.scale, norm.eps).unwrap();
            let eager = norm.forward(&x).silu();
            close(&flat(&fused), &flat(&eager), &format!("{shape:?} values"));
            let w = Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu));
            let inputs = [&x, &norm.scale];
            let g1 = Tensor::run_backward(&[(&fused * &w).sum(Kind::Float)], &inputs, false, false);
            let g2 = Tensor::run_backward(&[(&eager * &w).sum(Kind::Float)], &inputs, false, false);
            close(&flat(&g1[0]), &flat(&g2[0]), &format!("{shape:?} input gradient"));
            close(&flat(&g1[1]), &flat(&g2[1]), &format!("{shape:?} gain gradient"));
            // forward_silu takes the fused path here, and a transposed input gives the same.
            close(&flat(&norm.forward_silu(&x)), &flat(&eager), &format!("{shape:?} forward_silu"));
        }
        let vs = nn::VarStore::new(Device::Cpu);
        let norm = RmsNorm::new(vs.root() / "t", 6);
        let x = Tensor::randn([6, 9], (Kind::Float, Device::Cpu)).transpose(0, 1);
        close(&flat(&fused_rms_silu(&x, &norm.scale, norm.eps).unwrap()), &flat(&norm.forward(&x).silu()), "transposed");
    }

    #[test]
    fn the_fused_kernel_refuses_what_it_cannot_compute_and_forward_silu_falls_back() {
        let vs = nn::VarStore::new(Device::Cpu);
        let norm = RmsNorm::new(vs.root() / "n", 4);
        let wrong = Tensor::ones([2, 5], (Kind::Float, Device::Cpu));
        let err = fused_rms_silu(&wrong, &norm.scale, 1e-4).unwrap_err().to_string();
        assert!(err.contains("rms_silu: x [.., n] and g [n]"), "{err}");
        let double = Tensor::ones([2, 4], (Kind::Double, Device::Cpu));
        assert!(fused_rms_silu(&double, &norm.scale, 1e-4).unwrap_err().to_string().contains("float32 only"));
        // A double input goes the eager way and keeps its kind.
        let y = norm.forward_silu(&double);
        assert_eq!(y.kind(), Kind::Double);
        let expected = 1.0 / (1.0 + (-1.0f64 / (1.0f64 + 1e-4).sqrt()).exp()) / (1.0f64 + 1e-4).sqrt();
        assert!((y.double_value(&[0, 0]) - expected).abs() < 1e-6);
    }
}
