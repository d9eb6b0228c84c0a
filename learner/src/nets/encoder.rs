//! Observation encoder, as the reference's `rssm.Encoder` (`simple`, not strided).
//!
//! - image `[.., H, W, C]` u8 → `x = img/255 − 0.5` as `[N, H, W, C]`; for each stage `i` with
//!   `c_i = depth · mults[i]`: `x = silu(norm(maxpool₂(conv_k(x))))`, halving H and W; flattened
//!   in (h, w, c) order to `[.., (H/2^s)(W/2^s)c_last]`. H and W must divide by `2^s` (s = 4 stages).
//! - vector `[.., D]` f32 → `symlog` → MLP (`layers` × Linear → RMSNorm → SiLU) → `[.., units]`.
//! - embedding = concat(vector part, image part) `[.., E]`, whichever are present.
use super::conv::Conv2d;
use super::math::symlog;
use super::mlp::Mlp;
use super::norm::RmsNorm;
use super::ObsSpace;
use crate::preset::Preset;
use tch::{nn, Kind, Tensor};

/// The CNN over the image and the MLP over the vector.
#[derive(Debug)]
pub struct Encoder {
    /// The image's `(H, W, C)` when the observation has one.
    pub image: Option<(i64, i64, i64)>,
    /// The vector's width when the observation has one.
    pub vector: Option<i64>,
    /// CNN stages: convolution and its channel norm.
    pub cnn: Vec<(Conv2d, RmsNorm)>,
    /// The vector MLP, when there is a vector.
    pub mlp: Option<Mlp>,
    /// Width `E` of the embedding.
    pub embed: i64,
}

impl Encoder {
    /// An encoder for `obs` with the CNN/MLP sizes of `preset`.
    pub fn new(path: nn::Path, obs: &ObsSpace, preset: &Preset) -> Encoder {
        assert!(obs.image.is_some() || obs.vector.is_some(), "Encoder: the observation has neither image nor vector");
        let mut embed = 0;
        let mlp = obs.vector.map(|d| {
            let mlp = Mlp::new(&path / "mlp", d, preset.units, preset.enc_layers);
            embed += mlp.output();
            mlp
        });
        let mut cnn = Vec::new();
        if let Some((h, w, c)) = obs.image {
            let factor = 1i64 << preset.mults.len();
            assert!(h % factor == 0 && w % factor == 0, "Encoder: image {h}×{w} must divide by {factor} for {} stride-2 stages", preset.mults.len());
            let mut channels = c;
            for (i, m) in preset.mults.iter().enumerate() {
                let out = preset.depth * m;
                let conv = Conv2d::new(&path / format!("cnn{i}"), channels, out, preset.kernel, 1.0);
                let norm = RmsNorm::new(&path / format!("cnn{i}norm"), out);
                cnn.push((conv, norm));
                channels = out;
            }
            embed += (h / factor) * (w / factor) * channels;
        }
        Encoder { image: obs.image, vector: obs.vector, cnn, mlp, embed }
    }

    /// Embeds the observation: `image [.., H, W, C]` u8 and/or `vector [.., D]` f32 (with the
    /// same leading dims) to `[.., E]`. Pass exactly the parts the `ObsSpace` declared.
    pub fn forward(&self, image: Option<&Tensor>, vector: Option<&Tensor>) -> Tensor {
        assert_eq!(image.is_some(), self.image.is_some(), "Encoder: image given = {}, declared = {:?}", image.is_some(), self.image);
        assert_eq!(vector.is_some(), self.vector.is_some(), "Encoder: vector given = {}, declared = {:?}", vector.is_some(), self.vector);
        let mut parts = Vec::new();
        if let (Some(x), Some(mlp)) = (vector, &self.mlp) {
            parts.push(mlp.forward(&symlog(&x.to_kind(Kind::Float))));
        }
        if let (Some(img), Some((h, w, c))) = (image, self.image) {
            let size = img.size();
            let n = size.len();
            assert!(n >= 3 && size[n - 3..] == [h, w, c], "Encoder: expected image [.., {h}, {w}, {c}], got {size:?}");
            let lead = &size[..n - 3];
            let mut x = img.reshape([-1, h, w, c]).to_kind(Kind::Float) / 255.0 - 0.5;
            for (conv, norm) in &self.cnn {
                x = norm.forward_silu(&maxpool2(&conv.forward_nhwc(&x)));
            }
            let mut out = lead.to_vec();
            out.push(-1);
            parts.push(x.reshape(out.as_slice()));
        }
        Tensor::cat(&parts, -1)
    }
}

/// 2×2 max pooling with stride 2 of a channels-last `x [N, H, W, C]`.
fn maxpool2(x: &Tensor) -> Tensor {
    x.permute([0, 3, 1, 2]).max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false).permute([0, 2, 3, 1])
}
