//! RMSNorm with a learned scale, as DreamerV3's reference `Norm('rms')`.
//!
//! `y = x · rsqrt(mean(x²) + ε) · g` over one axis of size `n`, ε = 1e-4, `g [n]` initialised to
//! ones; computed in f32 and cast back to the input's kind.
use tch::{nn, Kind, Tensor};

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
}
