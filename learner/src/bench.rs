//! `learner bench`: seconds per train step of the agent on the input the reference stacks were
//! measured with — a batch of 16 sequences × 64 steps of a 64×64×3 u8 image and a 7-dim f32
//! vector, 6-dim continuous actions (`--input corridor`: the quickstart's 8×16 batches of
//! `toy/corridor`, where the update is overhead, not arithmetic) — with the parts of one step
//! timed apart:
//!
//! - `batch_fetch`: a batch as the buffer-server hands it over (u8 images, f32 vectors, actions
//!   and rewards, u8 flags, all laid out `[B, T, ..]` in host memory) copied into tensors
//!   (`Tensor::from_slice`), moved to the device and the flags turned to bool: a [`TrainBatch`].
//! - `world_model_forward`: the world-model loss, forward only.
//! - `imagination_forward`: the 15-step imagined rollouts from all `B·T` posterior states
//!   (no gradients, so forward only).
//! - `actor_critic_forward`: the policy, critic and replay-critic losses, forward only.
//! - `backward_and_optimizer_step`: the one backward pass through the summed loss, the LaProp
//!   update and the slow-critic update.
//!   Apart (`backward`, `optimizer_step`): the backward pass alone, and the LaProp update with
//!   the slow critic's.
//! - `train_update`: the whole `Agent::train` call (the four above and the metric copies).
//! - `acting_4_slots`: one `Agent::policy` call for 4 slots (host observations in, host actions
//!   out).
//! - `total`: `batch_fetch + train_update + acting_4_slots`, one turn of a learner that fetches,
//!   trains and acts once per update.
//!
//! `world_model_stream`: what `learner.world_model_readers` costs (Tandem_sameWM): the bytes one
//! update's world model takes, the Active's seconds to publish it into shared memory (and that
//! as a share of `train_update`), and the twin's seconds to copy it into its world model.
//!
//! Each value is the median over the measured steps, after one warm-up step.
//! `reference_context` carries the per-train-step seconds of the 2024 JAX reference and a PyTorch
//! eager port as they were handed to us with the task — measured once, on another machine — as
//! labelled context only: no ratio is formed with them, since a ratio is only fair with both sides
//! measured in the same run on the same machine.
use std::time::Instant;

use serde_json::{json, Value};
use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, AgentConfig, AgentError, PolicyMode, TrainBatch};
use crate::nets::{ActSpace, ObsSpace};
use crate::preset::Preset;

/// Why the benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The preset name is unknown.
    #[error("{0}")]
    Preset(String),
    /// The input name is unknown.
    #[error("{0}")]
    Input(String),
    /// `steps` was 0.
    #[error("bench needs at least one measured step, got 0")]
    NoSteps,
    /// Building or training the agent failed.
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// The world-model stream could not be measured.
    #[error("world-model stream: {0:#}")]
    Stream(anyhow::Error),
}

/// The benchmark input's sizes.
#[derive(Debug, Clone, Copy)]
struct Input {
    name: &'static str,
    batch: i64,
    length: i64,
    image: Option<(i64, i64, i64)>,
    vector: i64,
    action: ActSpace,
}

/// The input the reference stacks were measured with.
const REFERENCE_INPUT: Input = Input { name: "reference", batch: 16, length: 64, image: Some((64, 64, 3)), vector: 7, action: ActSpace::Continuous(6) };

/// `toy/corridor` at the quickstart's batch shape: 8×16 of a 9-dim vector (the one-hot cell and
/// the time left), two discrete actions. What every CPU-scale study's update costs.
const CORRIDOR_INPUT: Input = Input { name: "corridor", batch: 8, length: 16, image: None, vector: 9, action: ActSpace::Discrete(2) };

/// The inputs `learner bench --input` names.
pub const INPUT_NAMES: &[&str] = &["reference", "corridor"];

fn input_by_name(name: &str) -> Result<Input, BenchError> {
    match name {
        "reference" => Ok(REFERENCE_INPUT),
        "corridor" => Ok(CORRIDOR_INPUT),
        _ => Err(BenchError::Input(format!("unknown bench input {name:?}: use one of {}", INPUT_NAMES.join(", ")))),
    }
}

/// A batch in host memory, as the buffer-server delivers it.
struct RawBatch {
    image: Vec<u8>,
    vector: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    is_first: Vec<u8>,
    is_last: Vec<u8>,
    is_terminal: Vec<u8>,
}

impl RawBatch {
    /// Random observations and actions; each sequence starts an episode and is cut at its end.
    fn random(input: &Input, seed: u64) -> RawBatch {
        let mut s = proto::rng::SplitMix64::new(seed);
        let (b, t) = (input.batch as usize, input.length as usize);
        let pixels = input.image.map_or(0, |(h, w, c)| (h * w * c) as usize);
        let image = (0..b * t * pixels).map(|_| s.next_u64() as u8).collect();
        let mut uniform = |n: usize| -> Vec<f32> { (0..n).map(|_| (s.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0).collect() };
        let vector = uniform(b * t * input.vector as usize);
        let action = match input.action {
            ActSpace::Continuous(n) => uniform(b * t * n as usize),
            // One-hot, as the buffer-server hands discrete actions to the learner.
            ActSpace::Discrete(n) => uniform(b * t)
                .iter()
                .flat_map(|u| {
                    let pick = (((u + 1.0) / 2.0 * n as f32) as i64).min(n - 1);
                    (0..n).map(move |k| f32::from(k == pick))
                })
                .collect(),
        };
        let reward = uniform(b * t);
        let flag = |at: usize| (0..b * t).map(|i| u8::from(i % t == at)).collect::<Vec<u8>>();
        RawBatch { image, vector, action, reward, is_first: flag(0), is_last: flag(t - 1), is_terminal: vec![0; b * t] }
    }

    /// The measured conversion into a [`TrainBatch`] on `device`.
    fn to_train_batch(&self, input: &Input, device: Device) -> TrainBatch {
        let (b, t) = (input.batch, input.length);
        let flag = |x: &[u8]| Tensor::from_slice(x).view([b, t]).to_device(device).to_kind(Kind::Bool);
        TrainBatch {
            image: input.image.map(|(h, w, c)| Tensor::from_slice(&self.image).view([b, t, h, w, c]).to_device(device)),
            vector: Some(Tensor::from_slice(&self.vector).view([b, t, input.vector]).to_device(device)),
            prev_action: Tensor::from_slice(&self.action).view([b, t, input.action.dim()]).to_device(device),
            reward: Tensor::from_slice(&self.reward).view([b, t]).to_device(device),
            is_first: flag(&self.is_first),
            is_last: flag(&self.is_last),
            is_terminal: flag(&self.is_terminal),
        }
    }
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

/// Per-train-step seconds of the reference stacks for `preset`, as handed to us (measured once on
/// another machine): `(jax, pytorch_eager)`.
fn reference_seconds(preset: &str) -> Option<(f64, f64)> {
    match preset {
        "size1m" => Some((10.0, 3.2)),
        "size12m" => Some((34.0, 22.5)),
        _ => None,
    }
}

/// Runs `steps` measured train steps (after one warm-up) of `preset` on `device`, on the input
/// `input` names ([`INPUT_NAMES`]), and reports the JSON of the module header.
pub fn run(preset: &str, device: Device, steps: usize, input: &str) -> Result<Value, BenchError> {
    measure(preset, device, steps, input_by_name(input)?)
}

const FIELDS: [&str; 10] = [
    "batch_fetch",
    "world_model_forward",
    "imagination_forward",
    "actor_critic_forward",
    "backward_and_optimizer_step",
    "train_update",
    "acting_4_slots",
    "total",
    "backward",
    "optimizer_step",
];

fn measure(preset_name: &str, device: Device, steps: usize, input: Input) -> Result<Value, BenchError> {
    if steps == 0 {
        return Err(BenchError::NoSteps);
    }
    let preset = Preset::by_name(preset_name).map_err(BenchError::Preset)?;
    let obs = ObsSpace { image: input.image, vector: Some(input.vector) };
    let act = input.action;
    let mut agent = Agent::new(AgentConfig { preset, obs, act, device, seed: 0, explore: None })?;
    let raw = RawBatch::random(&input, 1);
    let slots = 4usize;
    let act_image = input.image.map(|(h, w, c)| Tensor::from_slice(&raw.image[..slots * (h * w * c) as usize]).view([slots as i64, h, w, c]));
    let act_vector = Tensor::from_slice(&raw.vector[..slots * input.vector as usize]).view([slots as i64, input.vector]);
    let mut state = agent.initial_state(slots);

    let mut samples: Vec<Vec<f64>> = vec![Vec::new(); FIELDS.len()];
    for step in 0..=steps {
        sync(device);
        let t0 = Instant::now();
        let batch = raw.to_train_batch(&input, device);
        sync(device);
        let fetch = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let m = agent.train(&batch)?;
        let train = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let first = vec![step == 0; slots];
        let _ = agent.policy(act_image.as_ref(), Some(&act_vector), &first, &mut state, PolicyMode::Explore)?;
        let acting = t2.elapsed().as_secs_f64();
        if step == 0 {
            continue;
        }
        let row = [
            fetch,
            m["time/world_model"],
            m["time/imagination"],
            m["time/actor_critic"],
            m["time/backward_step"],
            train,
            acting,
            fetch + train + acting,
            m["time/backward"],
            m["time/optimizer"],
        ];
        for (s, x) in samples.iter_mut().zip(row) {
            s.push(x);
        }
    }
    let medians: Vec<f64> = samples.iter_mut().map(|s| median(s)).collect();
    let seconds: serde_json::Map<String, Value> = FIELDS.iter().zip(&medians).map(|(k, v)| (k.to_string(), json!(v))).collect();
    let total = medians[7];
    // The reference figures were measured on the reference input only.
    let reference = if input.name == REFERENCE_INPUT.name { reference_seconds(preset_name) } else { None };
    let mut twin = Agent::new(agent.config().clone())?;
    let mut stream = crate::wm_stream::bench(&agent, &mut twin, steps).map_err(BenchError::Stream)?;
    stream["publish_share_of_train_update"] = json!(stream["publish_seconds"].as_f64().unwrap_or(0.0) / medians[5]);
    Ok(json!({
        "preset": preset_name,
        "device": format!("{device:?}").to_lowercase(),
        "threads": tch::get_num_threads(),
        "allocator": crate::alloc::policy(),
        "input": {
            "name": input.name,
            "batch": input.batch,
            "length": input.length,
            "image": input.image.map(|(h, w, c)| [h, w, c]),
            "vector": input.vector,
            "action": match input.action {
                ActSpace::Continuous(n) => format!("continuous {n}"),
                ActSpace::Discrete(n) => format!("discrete {n}"),
            },
            "dtype": "f32",
        },
        "steps": steps,
        "warmup_steps": 1,
        "params": agent.param_counts(),
        "seconds_per_step_median": seconds,
        "fetch_plus_acting_fraction": (medians[0] + medians[6]) / total,
        "world_model_stream": stream,
        "reference_context": reference.map(|(jax, pt)| json!({
            "seconds_per_step": {"jax": jax, "pytorch_eager": pt},
            "note": "supplied with the task, measured once on another machine: context only, not comparable with this run's figures (no ratio is formed)",
        })),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The world-model stream part of a bench takes this process's bench namespace: one at a time.
    static ONE_BENCH: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn bench_reports_every_part_and_the_reference_figures_only_as_labelled_context() {
        let _one = ONE_BENCH.lock().unwrap_or_else(|e| e.into_inner());
        // A small input keeps this fast; `run` uses the reference's 16×64 of 64×64×3 + 7.
        let small = Input { name: "small", batch: 2, length: 4, image: Some((16, 16, 3)), vector: 7, action: ActSpace::Continuous(6) };
        let v = measure("tiny", Device::Cpu, 2, small).unwrap();
        let s = &v["seconds_per_step_median"];
        for field in FIELDS {
            assert!(s[field].as_f64().is_some_and(|x| x > 0.0), "{field} in {v}");
        }
        let parts: f64 = FIELDS[1..5].iter().map(|f| s[*f].as_f64().unwrap()).sum();
        // Medians of parts need not add up exactly; the parts fit well inside the whole update.
        assert!(parts <= 1.5 * s["train_update"].as_f64().unwrap(), "{v}");
        let w = &v["world_model_stream"];
        assert!(w["bytes_per_update"].as_u64().unwrap() > 16 && w["publish_seconds"].as_f64().unwrap() > 0.0, "{w}");
        let f = v["fetch_plus_acting_fraction"].as_f64().unwrap();
        assert!(f > 0.0 && f < 1.0, "{v}");
        assert!(v["reference_context"].is_null(), "tiny has no reference figures: {v}");
        assert!(v.as_object().unwrap().keys().all(|k| !k.contains("speedup")), "no ratio against figures from another machine: {v}");
        assert_eq!(
            v["params"]["total"].as_i64().unwrap(),
            v["params"].as_object().unwrap().iter().filter(|(k, _)| *k != "total").map(|(_, n)| n.as_i64().unwrap()).sum::<i64>()
        );
        assert_eq!(reference_seconds("size1m"), Some((10.0, 3.2)));
        assert!(matches!(measure("huge", Device::Cpu, 1, small), Err(BenchError::Preset(_))));
    }

    #[test]
    fn the_corridor_input_is_a_vector_and_discrete_actions_at_the_quickstarts_batch_shape() {
        let _one = ONE_BENCH.lock().unwrap_or_else(|e| e.into_inner());
        let v = run("tiny", Device::Cpu, 1, "corridor").unwrap();
        assert_eq!(v["input"]["name"], "corridor");
        assert_eq!((v["input"]["batch"].as_i64(), v["input"]["length"].as_i64()), (Some(8), Some(16)));
        assert!(v["input"]["image"].is_null() && v["input"]["action"] == "discrete 2", "{v}");
        assert!(v["seconds_per_step_median"]["train_update"].as_f64().is_some_and(|x| x > 0.0), "{v}");
        let one_hot = RawBatch::random(&CORRIDOR_INPUT, 3).action;
        assert!(one_hot.chunks(2).all(|a| a.iter().sum::<f32>() == 1.0 && a.iter().all(|x| *x == 0.0 || *x == 1.0)));
        let err = run("tiny", Device::Cpu, 1, "cartpole").unwrap_err().to_string();
        assert!(err.contains("cartpole") && err.contains("reference") && err.contains("corridor"), "{err}");
    }
}
