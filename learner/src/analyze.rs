//! `learner analyze` (paper App. B.2, per-step analysis from identical starts): the final policy
//! of each named learner (its checkpoint in `<run_dir>/<id>/`) plays one evaluation episode, and
//! every step of it is scored without updating anything: reward, the world model's loss of that
//! step (total and per term, the whole episode observed from the zero state), the policy-input
//! autoencoder's reconstruction loss (App. A.8) and, on `dmc/point_mass_maze` (proprio), the
//! point's position, on `toy/maze` the agent's cell.
//!
//! Identical starts: each episode runs on a one-slot `eval` lease with the same seed, and the
//! actor seeds an episode from the lease seed and the slot's position in the lease, so every
//! learner starts from the same state (drawn from the seed as the env's reset draws it). On DMC,
//! `--start S.json` (an `actor replay` state file: qpos, qvel, act, qacc_warmstart, time, task
//! fields) starts every episode at that state instead: the lease carries it to the actor.
//!
//! Output: one JSON line per step in `--out` (keys `learner`, `t`, `reward`, `wm`, `wm/<term>`,
//! `policy_input`, `position` on `dmc/point_mass_maze`, `cell` = `[x, y]` on `toy/maze`), and a
//! JSON summary per learner on stdout.
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::config::Config;
use proto::control::{LeaseAmount, LeaseMode, ObsSpec};
use proto::names::services;
use proto::transport::Transport;
use tch::Kind;

use crate::agent::{Agent, PolicyMode};
use crate::folder::{Folder, RunInfo};
use crate::leasing::{HeartbeatThread, LeaseClient};
use crate::lockstep::{Finished, Lockstep};
use crate::run::LearnerMetrics;

/// How long one episode may take before the analysis gives up.
const EPISODE_TIMEOUT: Duration = Duration::from_secs(600);

/// `toy/maze`'s grid width (`WIDTH` in actor/src/env/maze.rs; the learner does not depend on
/// the actor crate): its observation is the one-hot of the cell `y * WIDTH + x`, then the
/// fraction of time left.
const TOY_MAZE_WIDTH: usize = 5;
/// `toy/maze`'s cells (`WIDTH * HEIGHT` in actor/src/env/maze.rs): the one-hot's length.
const TOY_MAZE_CELLS: usize = 30;

/// The (x, y) of a `toy/maze` observation (little-endian f32 bytes): the argmax of its one-hot
/// (the first of equal values); `None` if it holds fewer than [`TOY_MAZE_CELLS`] values.
fn toy_maze_cell(obs: &[u8]) -> Option<[usize; 2]> {
    let values: Vec<f32> = obs.chunks_exact(4).take(TOY_MAZE_CELLS).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
    if values.len() < TOY_MAZE_CELLS {
        return None;
    }
    let i = (0..TOY_MAZE_CELLS).fold(0, |best, i| if values[i] > values[best] { i } else { best });
    Some([i % TOY_MAZE_WIDTH, i / TOY_MAZE_WIDTH])
}

/// What `learner analyze` was asked for.
pub struct Options {
    /// This process's learner id (its leases and process name).
    pub id: String,
    /// The learners whose final policies play.
    pub learners: Vec<String>,
    /// The lease seed: the same start for every learner.
    pub seed: u64,
    /// The per-step JSON lines (default `<run_dir>/analyze-seed<seed>.jsonl`).
    pub out: Option<PathBuf>,
    /// DMC: the state file every episode starts at (else the start the seed draws).
    pub start: Option<PathBuf>,
}

/// Runs the analysis; returns the per-learner summaries.
pub fn run(config: &Config, opts: &Options) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(!opts.learners.is_empty(), "--learners: name at least one learner (its folder in {})", config.experiment.run_dir.display());
    // Every learner is checked before any actor time is spent.
    let mut agents = Vec::new();
    for id in &opts.learners {
        let folder = Folder::new(config.experiment.run_dir.join(id));
        let info = folder.wait_run_info(Duration::ZERO, || false)?;
        let dir = crate::checkpoint::complete(&folder.checkpoint())
            .with_context(|| format!("learner {id:?} has no checkpoint in {} (has it run?)", folder.dir.display()))?;
        let mut agent = crate::regime::fresh_agent(config, &info)?;
        agent.load(&dir).with_context(|| format!("learner {id:?}: cannot load {}", dir.display()))?;
        if let Some((first, _)) = agents.first() {
            let first: &RunInfo = first;
            anyhow::ensure!(
                (&first.env, &first.obs, &first.action) == (&info.env, &info.obs, &info.action),
                "learner {id:?} trained on {} ({:?}), {:?} on {}: analyze learners of one env",
                info.env,
                info.obs,
                opts.learners[0],
                first.env
            );
        }
        agents.push((info, agent));
    }
    let start = match &opts.start {
        None => None,
        Some(path) => {
            let env = &agents[0].0.env;
            anyhow::ensure!(
                env.starts_with("dmc/") || env.starts_with("metaworld/"),
                "--start {}: only dmc/<task> and metaworld/<task> envs start from a state file; these learners trained on {env} (use --seed)",
                path.display()
            );
            let text = std::fs::read_to_string(path).with_context(|| format!("--start: cannot read {}", path.display()))?;
            serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(&text).with_context(|| {
                format!("--start {}: not a JSON object (an `actor replay` state file: qpos, qvel, qacc_warmstart, time, task, …)", path.display())
            })?;
            Some(text)
        }
    };
    let ns = config.experiment.namespace();
    let transport = Transport::open(&ns, &services::learner_process(&opts.id))?;
    let mut leases = LeaseClient::new(&transport, &opts.id, &config.experiment.run_dir)?;
    let _heartbeats = HeartbeatThread::spawn(&ns, &opts.id);
    let metrics = LearnerMetrics::new();
    let out_path = opts.out.clone().unwrap_or_else(|| config.experiment.run_dir.join(format!("analyze-seed{}.jsonl", opts.seed)));
    let mut out = std::io::BufWriter::new(std::fs::File::create(&out_path).with_context(|| format!("cannot write {}", out_path.display()))?);
    let mut summaries = Vec::new();
    for (id, (info, agent)) in opts.learners.iter().zip(agents.iter_mut()) {
        let started = Instant::now();
        let episode = play(&transport, &mut leases, agent, info, opts.seed, start.clone(), &metrics).with_context(|| match &opts.start {
            Some(p) => format!("learner {id:?}: the episode from {} (the actor's log says whether that state fits {})", p.display(), info.env),
            None => format!("learner {id:?}: the episode of seed {}", opts.seed),
        })?;
        let rows = score(agent, info, &episode)?;
        for (t, row) in rows.iter().enumerate() {
            let mut line = row.clone();
            line["learner"] = serde_json::json!(id);
            line["t"] = serde_json::json!(t);
            writeln!(out, "{line}")?;
        }
        let mean = |k: &str| rows.iter().filter_map(|r| r[k].as_f64()).sum::<f64>() / rows.len().max(1) as f64;
        let start = proto::wire::batch_hash(proto::wire::HASH_START, &episode.window[0].obs);
        let summary = serde_json::json!({
            "learner": id, "regime": info.regime, "return": episode.ret, "length": episode.len,
            "wm_mean": mean("wm"), "policy_input_mean": mean("policy_input"),
            "start_obs_hash": format!("{start:016x}"), "start": opts.start, "seconds": started.elapsed().as_secs_f64(),
        });
        tracing::info!(learner = %id, ret = episode.ret, len = episode.len, "analysed");
        summaries.push(summary);
    }
    out.flush()?;
    Ok(serde_json::json!({ "env": agents[0].0.env, "seed": opts.seed, "out": out_path, "learners": summaries }))
}

/// One episode of `agent`'s evaluation policy on a fresh one-slot eval lease seeded `seed`,
/// every step kept.
fn play(
    transport: &Transport,
    leases: &mut LeaseClient,
    agent: &mut Agent,
    info: &RunInfo,
    seed: u64,
    start: Option<String>,
    metrics: &LearnerMetrics,
) -> anyhow::Result<Finished> {
    let held = leases.lease_from(transport, 1, LeaseMode::Eval, LeaseAmount::Episodes(1), seed, start, Duration::from_secs(120))?;
    let g = &held.grant;
    anyhow::ensure!(
        (&g.obs, &g.action) == (&info.obs, &info.action),
        "actor {:?} serves {} ({:?}, {:?}); the learners trained on {}: point analyze at an actor of that env",
        g.actor,
        g.env,
        g.obs,
        g.action,
        info.env
    );
    let mut lock = Lockstep::for_agent(agent, held, PolicyMode::Eval, true).with_window_cap(usize::MAX);
    let started = Instant::now();
    let mut steps = Vec::new();
    // When the server says the lease is over: its last steps may still be on their way.
    let mut ended: Option<Instant> = None;
    while !lock.all_done() {
        anyhow::ensure!(!transport.termination_requested(), "interrupted");
        anyhow::ensure!(started.elapsed() < EPISODE_TIMEOUT, "the episode did not end within {EPISODE_TIMEOUT:?}");
        if leases.keep_alive(transport)?.iter().any(|h| h.grant.lease_id == lock.lease_id()) {
            ended = Some(Instant::now());
        }
        anyhow::ensure!(
            ended.is_none_or(|t| t.elapsed() < Duration::from_secs(2)),
            "actor {:?} gave the lease back before the episode ended (its log says why)",
            lock.held.grant.actor
        );
        leases.poll_steps(transport, &mut steps)?;
        let busy = !steps.is_empty();
        for step in steps.drain(..) {
            if step.lease_id == lock.lease_id() {
                lock.take(step);
            }
        }
        if !(lock.act_with(agent, leases, transport, metrics)? || busy) {
            leases.wait(transport, Duration::from_millis(5))?;
        }
    }
    leases.forget(lock.lease_id());
    lock.finished.pop().context("the episode ended without a last step")
}

/// Per-step rows of one episode (module header).
fn score(agent: &Agent, info: &RunInfo, episode: &Finished) -> anyhow::Result<Vec<serde_json::Value>> {
    let device = agent.config().device;
    let batch = crate::ood::window_batch(&episode.window, &info.obs, &info.action, device);
    let host = |t: &tch::Tensor| Vec::<f64>::try_from(t.reshape([-1]).to_kind(Kind::Double).to_device(tch::Device::Cpu));
    let (losses, pae) = tch::no_grad(|| -> anyhow::Result<_> {
        let (terms, post) = agent.wm.step_losses(&batch.wm_inputs());
        let feats = agent.wm.rssm.feat(&post);
        let losses: Vec<(String, Vec<f64>)> = terms.iter().map(|(k, v)| Ok((k.clone(), host(v)?))).collect::<anyhow::Result<_>>()?;
        Ok((losses, host(&agent.pae.loss(&feats))?))
    })?;
    let maze = info.env == "dmc/point_mass_maze" && matches!(info.obs, ObsSpec::Vector { .. });
    let grid = info.env == "toy/maze" && matches!(info.obs, ObsSpec::Vector { .. });
    let rows = episode
        .window
        .iter()
        .enumerate()
        .map(|(t, step)| {
            let mut row = serde_json::json!({ "reward": step.reward, "is_first": step.is_first, "policy_input": pae[t] });
            for (k, v) in &losses {
                let key = if k == "model" { "wm".to_owned() } else { format!("wm/{k}") };
                row[key] = serde_json::json!(v[t]);
            }
            if maze {
                let f = |i: usize| f32::from_le_bytes(step.obs[4 * i..4 * i + 4].try_into().expect("4 bytes"));
                row["position"] = serde_json::json!([f(0), f(1)]);
            }
            if grid {
                row["cell"] = serde_json::json!(toy_maze_cell(&step.obs));
            }
            row
        })
        .collect();
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `toy/maze` observation as the actor writes it: one-hot of `y * 5 + x`, then time left.
    fn obs(x: usize, y: usize, left: f32) -> Vec<u8> {
        let mut v = [0.0f32; TOY_MAZE_CELLS + 1];
        v[y * TOY_MAZE_WIDTH + x] = 1.0;
        v[TOY_MAZE_CELLS] = left;
        v.iter().flat_map(|f| f.to_le_bytes()).collect()
    }

    #[test]
    fn toy_maze_cells_decode_from_the_one_hot() {
        // Start, goal (bottom-right), a cell in the middle; the time-left value never wins the
        // argmax, even at 1.0 (it is not among the first 30 values).
        assert_eq!(toy_maze_cell(&obs(0, 0, 1.0)), Some([0, 0]));
        assert_eq!(toy_maze_cell(&obs(4, 5, 0.02)), Some([4, 5]));
        assert_eq!(toy_maze_cell(&obs(3, 1, 0.5)), Some([3, 1]));
        for i in 0..TOY_MAZE_CELLS {
            assert_eq!(toy_maze_cell(&obs(i % 5, i / 5, 1.0)), Some([i % 5, i / 5]), "cell {i}");
        }
        assert_eq!(toy_maze_cell(&obs(1, 2, 0.0)[..4 * 29]), None, "too short");
    }
}
