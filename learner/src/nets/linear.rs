//! Dense layers with the reference's `trunc_normal_in` initialisation.
//!
//! - init: `W ~ 1.1368 · outscale / sqrt(fan_in) · TruncNormal(0, 1, [−2, 2])`, bias 0. The
//!   factor 1.1368 undoes the truncation's shrinkage of the standard deviation (0.8796), so
//!   `Var(W) ≈ outscale² / fan_in` (variance scaling on the fan-in).
//! - `Linear`: `y = x W + b`, `x [.., in]`, `W [in, out]`, `b [out]`.
//! - `BlockLinear`: `g` independent blocks, `x [.., in]` seen as `[.., g, in/g]`,
//!   `W [g, in/g, out/g]`, `y_k = x_k W_k`, flattened to `[.., out]` plus `b [out]`. Its
//!   fan-in is the whole `in` (the reference counts the block axis as receptive field).
use tch::{nn, Kind, Tensor};

/// The standard normal's CDF at −2 and 2, bounds of the truncated normal's inverse-CDF draw.
const PHI_MINUS_2: f64 = 0.022_750_131_948_179_195;
const PHI_PLUS_2: f64 = 0.977_249_868_051_820_8;

/// Draws `shape` from `1.1368 · outscale / sqrt(fan_in) · TruncNormal(0, 1, [−2, 2])` on the
/// path's device with tch's RNG (inverse CDF of a uniform draw), and registers it as `name`.
pub fn trunc_normal_in(path: &nn::Path, name: &str, shape: &[i64], fan_in: i64, outscale: f64) -> Tensor {
    if outscale == 0.0 {
        return path.zeros(name, shape);
    }
    let u = Tensor::empty(shape, (Kind::Float, path.device())).uniform_(PHI_MINUS_2, PHI_PLUS_2);
    let z = (u * 2.0 - 1.0).erfinv() * std::f64::consts::SQRT_2;
    let w = z.clamp(-2.0, 2.0) * (1.1368 * outscale / (fan_in as f64).sqrt());
    path.var_copy(name, &w)
}

/// `y = x W + b` with `W [in, out]` under `path / "weight"` and `b [out]` under `path / "bias"`.
#[derive(Debug)]
pub struct Linear {
    /// `W [in, out]`.
    pub weight: Tensor,
    /// `b [out]`, absent when built with `bias = false`.
    pub bias: Option<Tensor>,
}

impl Linear {
    /// A layer `in → out` with trunc-normal fan-in init scaled by `outscale` and a zero bias.
    pub fn new(path: nn::Path, input: i64, output: i64, outscale: f64, bias: bool) -> Linear {
        let weight = trunc_normal_in(&path, "weight", &[input, output], input, outscale);
        let bias = bias.then(|| path.zeros("bias", &[output]));
        Linear { weight, bias }
    }

    /// Input width.
    pub fn input(&self) -> i64 {
        self.weight.size()[0]
    }

    /// Output width.
    pub fn output(&self) -> i64 {
        self.weight.size()[1]
    }

    /// Maps `x [.., in]` to `[.., out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let size = x.size();
        assert_eq!(size.last().copied(), Some(self.input()), "Linear: expected [.., {}], got {size:?}", self.input());
        match &self.bias {
            // One fused GEMM with the bias as its addend (and one backward node), over the rows
            // of `x` flattened to a matrix.
            Some(b) => {
                let rows = x.reshape([-1, self.input()]);
                let y = b.addmm(&rows, &self.weight);
                let mut out = size;
                *out.last_mut().expect("an input axis") = self.output();
                y.reshape(out.as_slice())
            }
            None => x.matmul(&self.weight),
        }
    }
}

/// Block-diagonal dense layer: `blocks` independent `in/g → out/g` maps side by side.
#[derive(Debug)]
pub struct BlockLinear {
    /// `W [g, in/g, out/g]`.
    pub weight: Tensor,
    /// `b [out]`.
    pub bias: Tensor,
    /// Number of blocks `g`.
    pub blocks: i64,
}

impl BlockLinear {
    /// `in → out` in `blocks` groups; both widths must divide by `blocks`.
    pub fn new(path: nn::Path, input: i64, output: i64, blocks: i64, outscale: f64) -> BlockLinear {
        assert!(input % blocks == 0 && output % blocks == 0, "BlockLinear: in={input} and out={output} must both divide by blocks={blocks}");
        let shape = [blocks, input / blocks, output / blocks];
        let weight = trunc_normal_in(&path, "weight", &shape, input, outscale);
        let bias = path.zeros("bias", &[output]);
        BlockLinear { weight, bias, blocks }
    }

    /// Maps `x [.., in]` (block `k` = features `k·in/g .. (k+1)·in/g`) to `[.., out]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let w = self.weight.size();
        let (g, i, o) = (w[0], w[1], w[2]);
        let size = x.size();
        assert_eq!(size.last().copied(), Some(g * i), "BlockLinear: expected [.., {}], got {size:?}", g * i);
        let lead = &size[..size.len() - 1];
        let grouped = x.reshape([-1, g, i]).transpose(0, 1);
        // The bias as the batched GEMM's addend: block k's `[1, out/g]` broadcast over the rows.
        let y = self.bias.view([g, 1, o]).baddbmm(&grouped, &self.weight, 1.0, 1.0).transpose(0, 1);
        let mut out = lead.to_vec();
        out.push(g * o);
        y.reshape(out.as_slice())
    }
}

impl BlockLinear {
    /// [`BlockLinear::forward`] of `[own_k, shared]` per block without building that input:
    /// `own [N, g, a]` (block `k`'s own features) and `shared [N, c]` (the same for every
    /// block), `a + c = in/g`. Block `k`'s weight rows are its `a` own inputs then the `c`
    /// shared ones, so `y_k = own_k W_k[..a] + shared W_k[a..] + b_k`: the shared part is one
    /// dense GEMM `[N, c] × [c, g·out/g]` for all blocks, the own part one batched GEMM. The
    /// RSSM core's input is this shape (`c` = three hidden widths, the same for each of the `g`
    /// blocks), whose concatenated form repeats `shared` `g` times in memory. Equal to the
    /// concatenated form within rounding (the sum is split in two). Returns `[N, out]`.
    pub fn forward_shared(&self, own: &Tensor, shared: &Tensor) -> Tensor {
        let w = self.weight.size();
        let (g, i, o) = (w[0], w[1], w[2]);
        let (n, a) = (own.size()[0], own.size()[2]);
        let c = shared.size()[1];
        assert_eq!(own.size(), vec![n, g, a], "BlockLinear::forward_shared: own must be [N, {g}, a]");
        assert_eq!(shared.size(), vec![n, i - a], "BlockLinear::forward_shared: shared must be [{n}, {}]", i - a);
        let w_own = self.weight.narrow(1, 0, a);
        let w_shared = self.weight.narrow(1, a, c).permute([1, 0, 2]).reshape([c, g * o]);
        let y = self.bias.addmm(shared, &w_shared).view([n, g, o]).transpose(0, 1);
        y.baddbmm(&own.transpose(0, 1), &w_own, 1.0, 1.0).transpose(0, 1).reshape([n, g * o])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn trunc_normal_init_has_unit_fan_in_variance_and_stays_within_two_sigma() {
        // Var(TruncNormal[−2,2]) = 0.7737, so 1.1368² · 0.7737 / fan_in ≈ 1.0 / fan_in.
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let l = Linear::new(vs.root() / "l", 400, 500, 1.0, true);
        let w = &l.weight * 20.0; // sqrt(400) = 20 → unit variance
        let var = w.var(true).double_value(&[]);
        let max = w.abs().max().double_value(&[]);
        assert!((var - 1.0).abs() < 0.02, "variance {var}");
        assert!(max <= 2.0 * 1.1368 + 1e-5, "max {max}");
        assert_eq!(l.bias.unwrap().abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn the_fused_bias_gemms_equal_matmul_plus_bias_within_rounding_values_and_gradients() {
        // Linear (addmm) and BlockLinear (baddbmm) against the unfused form on a [3, 5, 600]
        // input (an inner dimension long enough to be split into blocks by the GEMM), values and
        // the gradients of input, weight and bias.
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let lin = Linear::new(vs.root() / "l", 600, 48, 1.0, true);
        let blk = BlockLinear::new(vs.root() / "b", 600, 48, 4, 1.0);
        tch::no_grad(|| blk.bias.shallow_clone().copy_(&Tensor::randn([48], (Kind::Float, Device::Cpu))));
        let x = Tensor::randn([3, 5, 600], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let flat = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
        let close = |a: &[f32], b: &[f32]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()));
        let bias = lin.bias.as_ref().unwrap();
        let unfused_lin = x.matmul(&lin.weight) + bias;
        let grouped = x.reshape([-1, 4, 150]).transpose(0, 1);
        let unfused_blk = grouped.bmm(&blk.weight).transpose(0, 1).reshape([3, 5, 48]) + &blk.bias;
        for (fused, unfused, params) in [(lin.forward(&x), unfused_lin, [&lin.weight, bias]), (blk.forward(&x), unfused_blk, [&blk.weight, &blk.bias])] {
            assert!(close(&flat(&fused), &flat(&unfused)));
            let w = Tensor::randn([3, 5, 48], (Kind::Float, Device::Cpu));
            let inputs = [&x, params[0], params[1]];
            let g1 = Tensor::run_backward(&[(&fused * &w).sum(Kind::Float)], &inputs, false, false);
            let g2 = Tensor::run_backward(&[(&unfused * &w).sum(Kind::Float)], &inputs, false, false);
            for (a, b) in g1.iter().zip(&g2) {
                assert!(close(&flat(a), &flat(b)));
            }
        }
    }

    #[test]
    fn the_shared_input_form_equals_the_concatenated_block_input_within_rounding_values_and_gradients() {
        // The RSSM core's shapes at size1m (8 blocks of 64 own + 192 shared inputs), fewer rows.
        tch::manual_seed(12);
        let (n, g, a, c, out) = (40, 8, 64, 192, 512);
        let vs = nn::VarStore::new(Device::Cpu);
        let blk = BlockLinear::new(vs.root() / "b", g * (a + c), out, g, 1.0);
        tch::no_grad(|| blk.bias.shallow_clone().copy_(&Tensor::randn([out], (Kind::Float, Device::Cpu))));
        let own = Tensor::randn([n, g, a], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let shared = Tensor::randn([n, c], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let concatenated = Tensor::cat(&[own.shallow_clone(), shared.unsqueeze(1).expand([n, g, c], false)], -1).reshape([n, -1]);
        let (ours, before) = (blk.forward_shared(&own, &shared), blk.forward(&concatenated));
        let flat = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            let (a, b) = (flat(a), flat(b));
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-5 * scale), "{what}: beyond rounding");
        };
        close(&ours, &before, "values");
        let w = Tensor::randn([n, out], (Kind::Float, Device::Cpu));
        let inputs = [&own, &shared, &blk.weight, &blk.bias];
        let g1 = Tensor::run_backward(&[(&ours * &w).sum(Kind::Float)], &inputs, false, false);
        let g2 = Tensor::run_backward(&[(&before * &w).sum(Kind::Float)], &inputs, false, false);
        for (what, (x, y)) in ["own", "shared", "weight", "bias"].iter().zip(g1.iter().zip(&g2)) {
            close(x, y, what);
        }
    }

    #[test]
    fn block_linear_equals_a_block_diagonal_dense_map() {
        // Two blocks 2→1: W_0 = [1, 2]ᵀ, W_1 = [3, 4]ᵀ; x = [1, 1, 1, −1]
        // → y = [1·1 + 1·2, 1·3 − 1·4] = [3, −1].
        let vs = nn::VarStore::new(Device::Cpu);
        let mut l = BlockLinear::new(vs.root() / "b", 4, 2, 2, 1.0);
        tch::no_grad(|| l.weight.copy_(&Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2, 1])));
        let y = l.forward(&Tensor::from_slice(&[1.0f32, 1.0, 1.0, -1.0]).view([1, 1, 4]));
        assert_eq!(y.size(), vec![1, 1, 2]);
        assert_eq!(Vec::<f32>::try_from(y.reshape([-1])).unwrap(), vec![3.0, -1.0]);
    }

    #[test]
    fn zero_outscale_gives_a_zero_layer() {
        let vs = nn::VarStore::new(Device::Cpu);
        let l = Linear::new(vs.root() / "z", 3, 4, 0.0, false);
        assert_eq!(l.weight.abs().sum(Kind::Float).double_value(&[]), 0.0);
        assert!(l.bias.is_none());
    }
}
