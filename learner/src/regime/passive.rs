//! The Passive agent (paper Alg. 1, 3): trains from scratch, with its own seed, on a finished
//! dataset (by default the Active's, through any view), as many updates as the Active made. With
//! `--interact fixed:N|ood:T` it collects data of its own policy into the dataset named after it,
//! sampled together with the original (`with_overlay`) from the first collection on.
//! `passive_same_wm` is the same with the Active's final world model, frozen (paper Alg. 2).
use proto::regime::{Interaction, Regime};
use std::time::Duration;

use super::source::BatchSource;
use super::{dataset_meta, Parts, Setup, Start};
use crate::folder::RunInfo;

pub(super) fn parts(s: &Setup) -> anyhow::Result<Parts> {
    let active = s.active_folder();
    let dataset = match &s.opts.dataset {
        Some(d) => d.clone(),
        None => active.wait_run_info(Duration::ZERO, || false)?.dataset,
    };
    let meta = dataset_meta(&s.config.experiment.run_dir, &dataset)?;
    let max_updates = match s.opts.max_updates {
        Some(m) => m,
        None => match (active.finished_updates()?, active.stopped()?) {
            (Some(u), _) => u,
            (None, Some(s)) => anyhow::bail!(
                "the Active in {} stopped at update {} before its end (summary.json has finished: false): resume it to its end, or give --max-updates",
                active.dir.display(),
                s.updates
            ),
            (None, None) => {
                anyhow::bail!("the Active in {} has not finished (no summary.json): give --max-updates, or wait for it to finish", active.dir.display())
            }
        },
    };
    let (batch_size, batch_length) = s.shape();
    let info = RunInfo {
        learner: s.id.to_owned(),
        regime: s.opts.regime,
        env: meta.env,
        obs: meta.obs,
        action: meta.action,
        dataset: dataset.clone(),
        recording: None,
        batch_size,
        batch_length,
        seed: s.offline_seed(),
        world_model_readers: 0,
        history: 0,
        threads: 0,
    };
    let collect_dataset = (s.opts.interact != Interaction::Never).then(|| s.id.to_owned());
    // A resumed learner's earlier collections are overlaid at once.
    let overlay = collect_dataset.as_ref().filter(|d| s.config.experiment.run_dir.join("datasets").join(d).join("meta.json").exists()).cloned();
    let source = BatchSource::Sample { dataset, view: s.opts.view.clone(), overlay };
    // Passive_sameWM trains only its actor-critic, on the Active's final world model.
    let start = if s.opts.regime == Regime::PassiveSameWm { Start::ActiveFinalWorldModel } else { Start::Fresh };
    Ok(Parts {
        info,
        start,
        source,
        schedule: s.schedule(false, s.opts.interact),
        max_updates: Some(max_updates),
        active: Some(active),
        collect_dataset,
        twin: None,
    })
}
