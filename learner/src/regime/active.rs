//! The Active agent (paper Alg. 1): leases `learner.slots` train slots for the whole run, stores
//! what it collects into `learner.dataset`, counts the env steps it receives, and trains on
//! batches sampled from that dataset and recorded (recording = the learner's name) for a Tandem
//! twin.
use proto::control::{LeaseAmount, LeaseMode};
use proto::regime::{Interaction, Regime};
use proto::transport::Transport;

use super::source::BatchSource;
use super::{Parts, Setup, Start, LEASE_WAIT};
use crate::folder::RunInfo;
use crate::leasing::{Held, LeaseClient};

pub(super) fn parts(s: &Setup, transport: &Transport, leases: &mut LeaseClient) -> anyhow::Result<(Parts, Held)> {
    refuse_unless!(
        s.opts.from_run.is_none() && s.opts.init == super::Init::Own && s.opts.max_updates.is_none(),
        "--from-run, --init and --max-updates are for offline regimes"
    );
    let dataset = s.config.learner.dataset.clone();
    let seed = s.opts.seed.unwrap_or(s.config.experiment.seed);
    let held =
        leases.lease(transport, s.config.learner.slots, LeaseMode::Train { dataset: dataset.clone() }, LeaseAmount::Steps(u64::MAX), seed, LEASE_WAIT)?;
    let g = &held.grant;
    let (batch_size, batch_length) = s.shape();
    let info = RunInfo {
        learner: s.id.to_owned(),
        regime: Regime::Active,
        env: g.env.clone(),
        obs: g.obs.clone(),
        action: g.action.clone(),
        dataset: dataset.clone(),
        // Named after the learner and its history by `Run::open`.
        recording: Some(s.id.to_owned()),
        batch_size,
        batch_length,
        seed,
        world_model_readers: s.config.learner.world_model_readers,
        // Set by `Run::open` once it knows whether this Active resumes.
        history: 0,
        threads: 0,
    };
    let source = BatchSource::Record { dataset, recording: s.id.to_owned() };
    Ok((
        Parts {
            info,
            start: Start::Fresh,
            source,
            schedule: s.schedule(true, Interaction::Never),
            max_updates: None,
            active: None,
            collect_dataset: None,
            twin: None,
        },
        held,
    ))
}
