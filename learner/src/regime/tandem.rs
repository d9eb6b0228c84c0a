//! The Tandem agent (paper Alg. 1): its own seed (or `--init same`), and at update `i` batch `i`
//! of the Active's recording, byte-identical — live beside a running Active (each replay waits
//! for the batch to be recorded) or later. Without `--max-updates` it replays until the Active
//! has stopped and every batch it trained on is replayed.
//!
//! Tandem_sameWM (Alg. 2) is the same replay, live beside an Active that streams its world
//! model (`learner.world_model_readers`): before update `i` it takes the Active's world model of
//! update `i` (`wm_stream`) and trains only its actor-critic.
use anyhow::Context;
use proto::regime::{Interaction, Regime};
use proto::transport::Transport;

use super::source::BatchSource;
use super::{Parts, Setup, Start, LEASE_WAIT};

pub(super) fn parts(s: &Setup, transport: &Transport) -> anyhow::Result<Parts> {
    let active = s.active_folder();
    let twin = active.wait_run_info(LEASE_WAIT, || transport.termination_requested())?;
    anyhow::ensure!(twin.regime == Regime::Active, "{} is a {} learner's folder; Tandem follows an Active one", active.dir.display(), twin.regime);
    let (b, t) = s.shape();
    anyhow::ensure!(
        (twin.batch_size, twin.batch_length) == (b, t),
        "the Active trained on {}×{} batches; this learner's buffer.batch_size × batch_length is {b}×{t}",
        twin.batch_size,
        twin.batch_length
    );
    let recording = twin.recording.clone().context("the Active recorded no batches")?;
    let finished = active.finished_updates()?;
    if let (Some(want), Some(have)) = (s.opts.max_updates, finished) {
        anyhow::ensure!(want <= have, "--max-updates {want}: the Active's recording {recording:?} holds {have} batches and the Active has stopped");
    }
    let same_wm = s.opts.regime == Regime::TandemSameWm;
    if same_wm {
        anyhow::ensure!(
            twin.world_model_readers > 0,
            "the Active {:?} ({}) streams no world model: start it with --set learner.world_model_readers=1 (one per tandem_same_wm learner)",
            twin.learner,
            active.dir.display()
        );
        anyhow::ensure!(
            finished.is_none(),
            "the Active {:?} has finished ({} holds summary.json): tandem_same_wm takes its world model live, beside a running Active",
            twin.learner,
            active.dir.display()
        );
    }
    let info = crate::folder::RunInfo {
        learner: s.id.to_owned(),
        regime: s.opts.regime,
        recording: Some(recording.clone()),
        seed: s.offline_seed(),
        world_model_readers: 0,
        ..twin.clone()
    };
    let source = BatchSource::Replay { recording, dataset: twin.dataset, hashes: active.hashes() };
    let max_updates = s.opts.max_updates.or(finished);
    let twin = same_wm.then(|| twin.learner.clone());
    // Tandem_sameWM trains only its actor-critic, on the Active's world model of each update.
    let start = if same_wm { Start::ActiveLiveWorldModel } else { Start::Fresh };
    Ok(Parts { info, start, source, schedule: s.schedule(false, Interaction::Never), max_updates, active: Some(active), collect_dataset: None, twin })
}
