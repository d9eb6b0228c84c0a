//! Observation decoder, as the reference's `rssm.Decoder` (`simple`, `bspace = 8`, not strided).
//!
//! Input `feat [.., F]` = concat(deter `[.., D]`, stoch flat `[.., S·K]`).
//! - image: minimum grid `h = H/2^s`, `w = W/2^s`, `c = depth · mults[s−1]`, `u = h·w·c`:
//!   `x0 = BlockLinear_g(deter) [.., u]` seen as `(g, h, w, c/g)` → `(h, w, (g, c/g))`;
//!   `x1 = Linear(silu(norm(Linear(stoch → 2·units)))) [.., u]` seen as `(h, w, c)`;
//!   `x = silu(norm(x0 + x1))`; then for stages `s−2 … 0`: `x = silu(norm(conv(up₂(x))))` with
//!   `depth · mults[i]` channels; finally `sigmoid(conv(up₂(x)))` with C channels →
//!   (`up₂` = repeat each pixel 2×2, as the reference; computed without building `up₂(x)`,
//!   see `Conv2d::forward_up2_nhwc`)
//!   `[.., H, W, C]` in `[0, 1]`. Loss: `Σ_{h,w,c} (x̂ − img/255)²`, per step `[..]`.
//! - vector: `MLP(feat) → Linear → [.., V]` predicting `symlog(v)`; loss `Σ_v (x̂ − symlog(v))²`.
use super::conv::Conv2d;
use super::linear::{BlockLinear, Linear};
use super::math::symlog;
use super::mlp::Mlp;
use super::norm::RmsNorm;
use super::ObsSpace;
use crate::preset::Preset;
use tch::{nn, Kind, Tensor};

/// The image half of the decoder.
#[derive(Debug)]
pub struct ImageDecoder {
    /// `(H, W, C)` of the decoded image.
    pub shape: (i64, i64, i64),
    /// Minimum grid `(h, w, c)` the transposed CNN starts from.
    pub grid: (i64, i64, i64),
    /// Blocks of `sp0`.
    pub bspace: i64,
    /// deter → grid, block-diagonal.
    pub sp0: BlockLinear,
    /// stoch → 2·units.
    pub sp1: Linear,
    /// Norm after `sp1`.
    pub sp1norm: RmsNorm,
    /// 2·units → grid.
    pub sp2: Linear,
    /// Norm of the summed grid.
    pub spnorm: RmsNorm,
    /// Upsampling stages: convolution and its channel norm.
    pub convs: Vec<(Conv2d, RmsNorm)>,
    /// Last convolution to the image channels.
    pub out: Conv2d,
}

/// The vector half of the decoder.
#[derive(Debug)]
pub struct VectorDecoder {
    /// Hidden layers on `feat`.
    pub mlp: Mlp,
    /// Prediction of `symlog(vector)`.
    pub out: Linear,
}

/// Reconstructions of one batch of model states.
#[derive(Debug)]
pub struct Recon {
    /// Predicted image `[.., H, W, C]` in `[0, 1]`.
    pub image: Option<Tensor>,
    /// Predicted `symlog(vector)` `[.., V]`.
    pub vector: Option<Tensor>,
}

/// Per-step reconstruction losses, each `[..]`.
#[derive(Debug)]
pub struct ReconLoss {
    /// `Σ_{h,w,c} (x̂ − img/255)²`.
    pub image: Option<Tensor>,
    /// `Σ_v (x̂ − symlog(v))²`.
    pub vector: Option<Tensor>,
}

/// Decodes model states back to observations.
#[derive(Debug)]
pub struct Decoder {
    /// Width of deter in `feat`.
    pub deter: i64,
    /// Width of the flat stoch in `feat`.
    pub stoch: i64,
    /// The image decoder when the observation has an image.
    pub image: Option<ImageDecoder>,
    /// The vector decoder when the observation has a vector.
    pub vector: Option<VectorDecoder>,
}

impl Decoder {
    /// A decoder for `obs` from `feat = [deter, stoch flat]` of `preset`'s sizes.
    pub fn new(path: nn::Path, obs: &ObsSpace, preset: &Preset) -> Decoder {
        let (deter, stoch) = (preset.deter, preset.stoch_flat());
        let vector = obs.vector.map(|v| {
            let mlp = Mlp::new(&path / "mlp", deter + stoch, preset.units, preset.dec_layers);
            let out = Linear::new(&path / "vec", mlp.output(), v, 1.0, true);
            VectorDecoder { mlp, out }
        });
        let image = obs.image.map(|(h, w, c)| {
            let stages = preset.mults.len();
            let factor = 1i64 << stages;
            assert!(h % factor == 0 && w % factor == 0, "Decoder: image {h}×{w} must divide by {factor}");
            let depths: Vec<i64> = preset.mults.iter().map(|m| preset.depth * m).collect();
            let grid = (h / factor, w / factor, depths[stages - 1]);
            let u = grid.0 * grid.1 * grid.2;
            let g = preset.dec_bspace;
            assert!(grid.2 % g == 0, "Decoder: grid channels {} must divide by bspace {g}", grid.2);
            let sp0 = BlockLinear::new(&path / "sp0", deter, u, g, 1.0);
            let sp1 = Linear::new(&path / "sp1", stoch, 2 * preset.units, 1.0, true);
            let sp1norm = RmsNorm::new(&path / "sp1norm", 2 * preset.units);
            let sp2 = Linear::new(&path / "sp2", 2 * preset.units, u, 1.0, true);
            let spnorm = RmsNorm::new(&path / "spnorm", grid.2);
            let mut channels = grid.2;
            let mut convs = Vec::new();
            for i in (0..stages - 1).rev() {
                let conv = Conv2d::new(&path / format!("conv{i}"), channels, depths[i], preset.kernel, 1.0);
                convs.push((conv, RmsNorm::new(&path / format!("conv{i}norm"), depths[i])));
                channels = depths[i];
            }
            let out = Conv2d::new(&path / "imgout", channels, c, preset.kernel, 1.0);
            ImageDecoder { shape: (h, w, c), grid, bspace: g, sp0, sp1, sp1norm, sp2, spnorm, convs, out }
        });
        Decoder { deter, stoch, image, vector }
    }

    /// Reconstructs the observation from `feat [.., deter + stoch·classes]`.
    pub fn forward(&self, feat: &Tensor) -> Recon {
        let size = feat.size();
        let f = self.deter + self.stoch;
        assert_eq!(size.last().copied(), Some(f), "Decoder: expected feat [.., {f}], got {size:?}");
        let lead = size[..size.len() - 1].to_vec();
        let vector = self.vector.as_ref().map(|v| v.out.forward(&v.mlp.forward(feat)));
        let image = self.image.as_ref().map(|d| {
            let deter = feat.narrow(-1, 0, self.deter).reshape([-1, self.deter]);
            let stoch = feat.narrow(-1, self.deter, self.stoch).reshape([-1, self.stoch]);
            let n = deter.size()[0];
            let (h, w, c) = d.grid;
            let g = d.bspace;
            // Block k of deter fills channels k·c/g .. (k+1)·c/g of every grid cell.
            let x0 = d.sp0.forward(&deter).view([n, g, h, w, c / g]).permute([0, 2, 3, 1, 4]).reshape([n, h, w, c]);
            let x1 = d.sp2.forward(&d.sp1norm.forward_silu(&d.sp1.forward(&stoch))).view([n, h, w, c]);
            let mut x = d.spnorm.forward_silu(&(x0 + x1));
            for (conv, norm) in &d.convs {
                x = norm.forward_silu(&conv.forward_up2_nhwc(&x));
            }
            let x = d.out.forward_up2_nhwc(&x).sigmoid();
            let (hh, ww, cc) = d.shape;
            let mut out = lead.clone();
            out.extend([hh, ww, cc]);
            x.reshape(out.as_slice())
        });
        Recon { image, vector }
    }

    /// Per-step losses of `feat [.., F]` against `image [.., H, W, C]` u8 and `vector [.., V]`.
    pub fn loss(&self, feat: &Tensor, image: Option<&Tensor>, vector: Option<&Tensor>) -> ReconLoss {
        let recon = self.forward(feat);
        let image = recon.image.map(|pred| {
            let target = image.expect("Decoder::loss: the model decodes an image but none was given");
            assert_eq!(pred.size(), target.size(), "Decoder::loss: image prediction vs target shape");
            let target = target.to_kind(Kind::Float) / 255.0;
            (pred - target).square().sum_dim_intlist([-3, -2, -1].as_slice(), false, Kind::Float)
        });
        let vector = recon.vector.map(|pred| {
            let target = vector.expect("Decoder::loss: the model decodes a vector but none was given");
            assert_eq!(pred.size(), target.size(), "Decoder::loss: vector prediction vs target shape");
            (pred - symlog(&target.to_kind(Kind::Float))).square().sum_dim_intlist(-1, false, Kind::Float)
        });
        ReconLoss { image, vector }
    }
}
