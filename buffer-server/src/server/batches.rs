//! Batches: a learner's request sampled from a view (or replayed from a recording), checked,
//! recorded for a Tandem twin, and published on the learner's batch stream; a replay of a batch
//! not recorded yet is parked until it is.
use super::*;

impl BufferServer {
    /// [`BufferServer::try_batch`], with damaged storage (a dataset, a recording) answered as an error
    /// naming it: the server serves on.
    fn batch_outcome(&mut self, req: &BatchRequest) -> Result<BatchOutcome, ServerError> {
        match self.try_batch(req) {
            Err(ServerError::Store(e)) => {
                tracing::error!(learner = %req.learner, error = %e, "a batch request met damaged storage");
                Ok(BatchOutcome::Ready(error(ErrorCode::Internal, e.to_string())))
            }
            other => other,
        }
    }

    /// Answers a batch request now, or parks a replay of a batch not yet recorded.
    pub(super) fn batch(&mut self, call: ControlCall, id: u64, request: BatchRequest) -> Result<(), ServerError> {
        match self.batch_outcome(&request)? {
            BatchOutcome::Ready(reply) => self.answer(call, id, reply),
            BatchOutcome::NotYet(_) => {
                let deadline = Instant::now() + Duration::from_millis(request.timeout_ms);
                self.parked.push(Parked { call, id, request, deadline });
                Ok(())
            }
        }
    }

    /// Serves parked replays whose batch exists now, and times out the others.
    pub(super) fn serve_parked(&mut self) -> Result<bool, ServerError> {
        let mut served = false;
        for p in std::mem::take(&mut self.parked) {
            match self.batch_outcome(&p.request)? {
                BatchOutcome::Ready(reply) => {
                    served = true;
                    self.answer(p.call, p.id, reply)?;
                }
                BatchOutcome::NotYet(why) if Instant::now() >= p.deadline => {
                    served = true;
                    let msg = format!("{why}, still after {} ms", p.request.timeout_ms);
                    // Not a fault: the limiter (or a replay of a batch not recorded yet) asks the
                    // learner to come back later.
                    tracing::debug!(learner = %p.request.learner, %msg, "batch not ready");
                    self.metrics.batch_not_ready.inc();
                    self.deliver(p.call, p.id, &error(ErrorCode::Timeout, msg));
                }
                BatchOutcome::NotYet(_) => self.parked.push(p),
            }
        }
        Ok(served)
    }

    /// A batch request in phases: where its windows come from ([`BufferServer::batch_source`]),
    /// which windows ([`choose_windows`]), the recording entry they will be ([`record_entry`]),
    /// every step checked, then the batch written into the learner's stream and, once it is
    /// delivered, recorded.
    fn try_batch(&mut self, req: &BatchRequest) -> Result<BatchOutcome, ServerError> {
        let started = Instant::now();
        let fail = |code, msg: String| Ok(BatchOutcome::Ready(error(code, msg)));
        let src = match self.batch_source(req)? {
            Ok(src) => src,
            Err(now) => return Ok(now),
        };
        let (ds, mut ov) = source_datasets(&mut self.datasets, &src);
        let seed = self.config.experiment.seed;
        let learner = self.learners.entry(req.learner.clone()).or_insert_with(|| LearnerBatches::new(seed, &req.learner));
        let windows = match choose_windows(&self.config, &self.recordings, learner, req, &src, ds, ov.as_deref()) {
            Ok(w) => w,
            Err(now) => return Ok(now),
        };
        // Nothing is recorded for a learner that cannot receive the batch.
        if learner.writer.as_ref().is_none_or(|w| w.readers().is_empty()) {
            return fail(
                ErrorCode::NoBatchStream,
                format!("learner {:?} has no connected batch stream: send OpenBatches and connect to the service it names first", req.learner),
            );
        }
        let (index, to_record) = match &req.mode {
            BatchMode::Replay { index, .. } => (Some(*index), None),
            BatchMode::Sample => (None, None),
            BatchMode::Record { recording, .. } => match record_entry(&self.config, &mut self.recordings, recording, req, &src, ds, ov.as_deref(), &windows) {
                Ok((i, entry)) => (Some(i), Some((recording.clone(), entry))),
                Err(now) => return Ok(now),
            },
        };
        let meta = batch_meta(req, &ds.meta, index);
        let mut pool = Pool { base: (&ds.index, &mut ds.maps), overlay: ov.as_mut().map(|o| (&o.index, &mut o.maps)) };
        if let Err(e) = check_windows(&mut pool, &windows, &meta, &src) {
            return fail(ErrorCode::Internal, e);
        }
        let (service, hash) = match publish_batch(&self.transport, learner, &mut pool, &windows, &meta) {
            Ok(Ok(sent)) => sent,
            Ok(Err(e)) => {
                // Delivered zero-filled: close the stream so the frame is never read (the learner gets
                // this error, not the batch; it reopens its stream) and record nothing.
                tracing::error!(error = %e, learner = %req.learner, "a step failed to read after validation; the batch is withheld");
                self.learners.remove(&req.learner);
                let detail = format!("{e} (read after validation; the batch was withheld and the learner's batch stream closed)");
                return fail(ErrorCode::Internal, format!("dataset {:?}: {detail}", src.dataset));
            }
            Err(e) => {
                self.learners.remove(&req.learner);
                return fail(ErrorCode::Timeout, format!("could not deliver the batch to learner {:?}: {e}", req.learner));
            }
        };
        if let Some((recording, entry)) = to_record {
            if let Err(e) = self.keep_record(&recording, entry) {
                self.learners.remove(&req.learner);
                return fail(ErrorCode::Internal, e);
            }
        }
        let learner = self.learners.get_mut(&req.learner).expect("served above");
        learner.running_hash = hash;
        if !matches!(req.mode, BatchMode::Replay { .. }) {
            learner.sampled += 1;
        }
        self.metrics.batches.inc();
        self.metrics.batch_seconds.observe(started.elapsed().as_secs_f64());
        Ok(BatchOutcome::Ready(Reply::Batch(BatchReady { index, service, running_hash: hash })))
    }

    /// Appends a delivered batch's windows to its recording; the error text (the batch is then
    /// withheld) names the recording and the batch.
    fn keep_record(&mut self, recording: &str, entry: Vec<RecordedWindow>) -> Result<(), String> {
        let rec = self.recordings.get_mut(recording).expect("opened by record_entry");
        if let Err(e) = rec.append(entry) {
            tracing::error!(error = %e, recording, "a delivered batch could not be recorded; withheld");
            let batch = rec.entries.len();
            return Err(format!("recording {recording:?} could not take batch {batch}: {e} (the batch was withheld and the learner's batch stream closed)"));
        }
        self.metrics.recording_batches.with_label_values(&[recording]).set(rec.entries.len() as i64);
        Ok(())
    }

    /// The dataset and view a batch request reads (a replay: its recording's), opened and
    /// checked; or the answer to give now (a malformed request, an unknown view or dataset, a
    /// recording that does not exist yet).
    #[allow(clippy::result_large_err)]
    fn batch_source(&mut self, req: &BatchRequest) -> Result<Result<BatchSource, BatchOutcome>, ServerError> {
        let fail = |code, msg: String| Ok(Err(BatchOutcome::Ready(error(code, msg))));
        if !valid_name(&req.learner) || !valid_name(&req.dataset) {
            return fail(
                ErrorCode::Malformed,
                format!("learner {:?} / dataset {:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'", req.learner, req.dataset),
            );
        }
        if req.batch_size == 0 || req.batch_length == 0 || req.batch_size as u64 * req.batch_length as u64 > 1 << 20 {
            return fail(
                ErrorCode::Malformed,
                format!("batch {}×{} is invalid: both must be ≥ 1 and their product ≤ 1048576", req.batch_size, req.batch_length),
            );
        }
        // A replay reads the dataset and view its recording was made from (a recording file
        // naming no view is refused here; a request's own view was checked as it was decoded).
        let (dataset, view_name) = match &req.mode {
            BatchMode::Replay { recording, .. } => match self.recording(recording)? {
                Some(r) if (r.meta.batch_size, r.meta.batch_length) == (req.batch_size, req.batch_length) => (r.meta.dataset.clone(), r.meta.view.clone()),
                Some(r) => {
                    let (b, t) = (r.meta.batch_size, r.meta.batch_length);
                    return fail(
                        ErrorCode::Malformed,
                        format!("recording {recording:?} holds {b}×{t} batches; the request asks for {}×{}", req.batch_size, req.batch_length),
                    );
                }
                None => return Ok(Err(BatchOutcome::NotYet(format!("recording {recording:?} does not exist")))),
            },
            _ => (req.dataset.clone(), req.view.to_string()),
        };
        let Some(view) = View::parse(&view_name) else {
            return fail(ErrorCode::UnknownView, format!("view {view_name:?} is not served: use {VIEW_NAMES}"));
        };
        if !self.datasets.contains_key(&dataset) && !self.open_dataset(&dataset, None)? {
            let known = self.dataset_names(|_| true)?;
            return fail(ErrorCode::UnknownDataset, format!("no dataset {dataset:?} under {} (datasets there: {known:?})", self.datasets_dir().display()));
        }
        if let Some(overlay) = view.overlay() {
            if let Some(why) = self.check_overlay(&dataset, overlay)? {
                return fail(ErrorCode::UnknownDataset, why);
            }
        }
        Ok(Ok(BatchSource { dataset, view_name, view }))
    }

    /// Creates the batch stream of `learner` (once); the learner then connects a reader to it.
    pub(super) fn open_batches(&mut self, learner: &str, running_hash: Option<u64>) -> Result<Reply, ServerError> {
        if !valid_name(learner) {
            return Ok(error(ErrorCode::Malformed, format!("learner {learner:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'")));
        }
        let service = self.transport.namespace().service(&services::learner_batches(learner));
        let seed = self.config.experiment.seed;
        let entry = self.learners.entry(learner.to_owned()).or_insert_with(|| LearnerBatches::new(seed, learner));
        if entry.writer.is_none() {
            entry.writer = Some(StreamWriter::create(&self.transport, &service, StreamOptions::for_batches())?);
        }
        if let Some(hash) = running_hash {
            entry.running_hash = hash;
        }
        Ok(Reply::BatchesOpen { service })
    }

    /// The recording `name`, loaded from disk on first use; `None` if it does not exist yet.
    pub(super) fn recording(&mut self, name: &str) -> Result<Option<&Recording>, ServerError> {
        if !self.recordings.contains_key(name) {
            let dir = self.config.experiment.run_dir.join("recordings");
            if !dir.join(format!("{name}.rec")).exists() {
                return Ok(None);
            }
            self.recordings.insert(name.to_owned(), Recording::load(&dir, name)?);
        }
        Ok(self.recordings.get(name))
    }
}

/// Where a batch request's windows come from.
struct BatchSource {
    dataset: String,
    view_name: String,
    view: View,
}

/// The windows of a batch: sampled from the view within the train ratio (`Sample`, `Record`),
/// or those of the recorded entry (`Replay`); or the answer to give now (one per request: its
/// size does not matter, hence the `allow`).
#[allow(clippy::result_large_err)]
fn choose_windows(
    config: &Config,
    recordings: &HashMap<String, Recording>,
    learner: &mut LearnerBatches,
    req: &BatchRequest,
    src: &BatchSource,
    ds: &Dataset,
    ov: Option<&Dataset>,
) -> Result<Vec<WindowStart>, BatchOutcome> {
    let fail = |code, msg: String| Err(BatchOutcome::Ready(error(code, msg)));
    let (dataset, view_name) = (&src.dataset, &src.view_name);
    let t = req.batch_length as u64;
    match &req.mode {
        BatchMode::Sample | BatchMode::Record { .. } => {
            let inserted = ds.index.len + ov.map_or(0, |o| o.index.len);
            let limiter = RatioLimiter { train_ratio: config.buffer.train_ratio, batch_steps: req.batch_size as u64 * t, min_steps: config.buffer.min_steps };
            if !limiter.may_serve(learner.sampled, inserted) {
                return Err(BatchOutcome::NotYet(format!(
                    "learner {:?} has had {} batches; train ratio {} with {}×{} batches and min_steps {} allows {} after {} env steps",
                    req.learner,
                    learner.sampled,
                    limiter.train_ratio,
                    req.batch_size,
                    t,
                    limiter.min_steps,
                    limiter.allowed(inserted),
                    inserted
                )));
            }
            let capacity = config.buffer.capacity_steps;
            let spans = views::spans(&src.view, dataset, &ds.index, ov.map(|o| &o.index), capacity, config.experiment.seed);
            learner.sampler.set_spans(spans);
            match learner.sampler.sample_batch(req.batch_size as usize, t) {
                Some(windows) => Ok(windows),
                None => fail(
                    ErrorCode::NoCapacity,
                    format!("dataset {dataset:?} view {view_name:?} holds no window of {t} steps yet ({inserted} steps stored, capacity {capacity})"),
                ),
            }
        }
        BatchMode::Replay { recording, index } => {
            let rec = recordings.get(recording).expect("loaded by batch_source");
            let Some(entry) = rec.entries.get(*index as usize) else {
                if let Some(damage) = &rec.damage {
                    return fail(ErrorCode::Internal, format!("batch {index} of recording {recording:?} cannot be replayed: {damage}"));
                }
                return Err(BatchOutcome::NotYet(format!("batch {index} of recording {recording:?} is not recorded ({} are)", rec.entries.len())));
            };
            if entry.is_empty() {
                return fail(ErrorCode::Malformed, format!("batch {index} of recording {recording:?} was lost: its learner trained on it, but the buffer-server stopped before recording it; a Tandem cannot replay this recording past batch {index}"));
            }
            // A recorded window stays valid whatever the view's bounds are now (evicted steps
            // stay on disk and in the index).
            match resolve_windows(&ds.index, ov.map(|o| &o.index), entry, t) {
                Some(w) => Ok(w),
                None => fail(
                    ErrorCode::Internal,
                    format!("batch {index} of recording {recording:?} refers to steps dataset {dataset:?} (view {view_name:?}) does not hold"),
                ),
            }
        }
    }
}

/// The entry `windows` will be in `recording` (opened or created for this dataset and view), and
/// its index; it is appended only once the batch is delivered, so a Tandem never replays a batch
/// its Active did not get. Or the answer to give now.
#[allow(clippy::too_many_arguments, clippy::result_large_err)]
fn record_entry(
    config: &Config,
    recordings: &mut HashMap<String, Recording>,
    recording: &str,
    req: &BatchRequest,
    src: &BatchSource,
    ds: &Dataset,
    ov: Option<&Dataset>,
    windows: &[WindowStart],
) -> Result<(u64, Vec<RecordedWindow>), BatchOutcome> {
    let fail = |code, msg: String| Err(BatchOutcome::Ready(error(code, msg)));
    let (dataset, view_name) = (&src.dataset, &src.view_name);
    let entry: Vec<RecordedWindow> = windows
        .iter()
        .map(|w| {
            let part = if w.overlay { &ov.expect("overlay windows come from an overlay").index } else { &ds.index };
            let (source, slot) = part.streams[w.stream];
            RecordedWindow { overlay: w.overlay, source, slot, first_seq: part.seq(w.stream, w.start) }
        })
        .collect();
    let dir = config.experiment.run_dir.join("recordings");
    let rec = match recordings.entry(recording.to_owned()) {
        std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
        std::collections::hash_map::Entry::Vacant(v) => {
            let meta = RecordingMeta {
                name: recording.to_owned(),
                dataset: dataset.clone(),
                view: view_name.clone(),
                batch_size: req.batch_size,
                batch_length: req.batch_length,
                learner: req.learner.clone(),
                id: None,
            };
            match Recording::open(&dir, meta) {
                Ok(r) => v.insert(r),
                Err(e) => return fail(ErrorCode::Malformed, e.to_string()),
            }
        }
    };
    if (rec.meta.dataset.as_str(), rec.meta.view.as_str()) != (dataset.as_str(), view_name.as_str()) {
        let (d, v) = (&rec.meta.dataset, &rec.meta.view);
        return fail(
            ErrorCode::Malformed,
            format!("recording {recording:?} is of dataset {d:?} view {v:?}; the request asks for {dataset:?} view {view_name:?}: use another recording name"),
        );
    }
    if let BatchMode::Record { at: Some(at), .. } = req.mode {
        let len = rec.entries.len() as u64;
        if at > len {
            // The learner trained on batches whose entries never reached the file (this server
            // stopped between delivering and recording them): holes keep the indices the learner's
            // update counts, and a Tandem replaying one stops there with an error naming it.
            tracing::error!(recording, learner = %req.learner, at, holes = at - len, "the learner is past the recording's end: batches {len}..{at} were delivered but never recorded; they are marked lost (a Tandem cannot replay past batch {len})");
            for _ in len..at {
                if let Err(e) = rec.append_hole() {
                    return fail(ErrorCode::Internal, format!("recording {recording:?}: {e}"));
                }
            }
        }
        if at < len {
            match rec.set_aside_from(at) {
                Ok(kept) => {
                    tracing::warn!(recording, learner = %req.learner, at, set_aside = len - at, copy = %kept.display(), "the learner resumed at batch {at} (killed after its checkpoint): the recorded batches of the updates it lost are set aside; recording from {at} on")
                }
                Err(e) => return fail(ErrorCode::Internal, format!("recording {recording:?}: {e}")),
            }
        }
    }
    Ok((rec.entries.len() as u64, entry))
}

/// The dataset a batch is cut from, and its overlay (`with_overlay` views).
fn source_datasets<'d>(datasets: &'d mut HashMap<String, Dataset>, src: &BatchSource) -> (&'d mut Dataset, Option<&'d mut Dataset>) {
    match src.view.overlay() {
        None => (datasets.get_mut(&src.dataset).expect("opened by batch_source"), None),
        Some(o) => {
            let [ds, ov] = datasets.get_disjoint_mut([src.dataset.as_str(), o]);
            (ds.expect("opened by batch_source"), Some(ov.expect("checked by batch_source")))
        }
    }
}

/// Validates every step of the windows (readable, and of the dataset's sizes) before anything is
/// written into shared memory, so a damaged store never yields a half-written or zero-filled batch.
fn check_windows(pool: &mut Pool<'_>, windows: &[WindowStart], meta: &BatchMeta, src: &BatchSource) -> Result<(), String> {
    for w in windows {
        for k in 0..meta.length as u64 {
            if let Err(e) = crate::batch::check_step(pool, w, k, meta) {
                let name = if w.overlay { src.view.overlay().unwrap_or_default() } else { src.dataset.as_str() };
                return Err(format!("dataset {name:?}: {e}"));
            }
        }
    }
    Ok(())
}

/// Cuts the batch straight into the learner's batch stream and wakes the learner. Returns the
/// stream's service and the running hash after this batch; inside, the step that failed to read
/// after validation (the frame then went out zero-filled and must not be read).
fn publish_batch(
    transport: &Transport,
    learner: &mut LearnerBatches,
    pool: &mut Pool<'_>,
    windows: &[WindowStart],
    meta: &BatchMeta,
) -> Result<Result<(String, u64), crate::index::ReadError>, proto::transport::TransportError> {
    let layout = BatchLayout::of(meta).expect("sizes were bounded by batch_source");
    let writer = learner.writer.as_mut().expect("the caller checked the batch stream");
    let service = writer.service().to_owned();
    let prev = learner.running_hash;
    let mut hash = prev;
    let mut read_error = None;
    // SAFETY: `assemble` writes every byte of the slice (sections and padding), and so does the
    // zero fill after a read error.
    let sent = unsafe {
        writer.publish_in_place(transport, PayloadKind::Batch, meta.index, layout.total, |buf| {
            if let Err(e) = crate::batch::assemble(pool, windows, meta, &layout, buf) {
                read_error = Some(e);
                for b in buf.iter_mut() {
                    b.write(0);
                }
            }
            hash = crate::batch::finish_hash(prev, buf);
        })
    };
    writer.flush(transport);
    sent?;
    Ok(read_error.map_or(Ok((service, hash)), Err))
}

/// The batch header of a request on a dataset of `meta`'s specs (`index`: its recording index).
fn batch_meta(req: &BatchRequest, meta: &DatasetMeta, index: Option<u64>) -> BatchMeta {
    let (obs_kind, obs_bytes) = (meta.obs.kind(), meta.obs.bytes());
    let (action_kind, action_len) = (meta.action.kind(), meta.action.values());
    BatchMeta {
        batch_size: req.batch_size,
        length: req.batch_length,
        obs_kind,
        action_kind,
        obs_bytes,
        action_len,
        index: index.unwrap_or(u64::MAX),
        running_hash: 0,
    }
}

enum BatchOutcome {
    Ready(Reply),
    /// Not servable yet (a replay of a batch not recorded yet, or a learner ahead of its train
    /// ratio); the text says why, for the timeout error.
    NotYet(String),
}

/// Maps recorded windows back to stream positions of the base (or overlay) dataset; `None` if a
/// step is not held.
fn resolve_windows(base: &Index, overlay: Option<&Index>, entry: &[RecordedWindow], length: u64) -> Option<Vec<WindowStart>> {
    entry
        .iter()
        .map(|w| {
            let index = if w.overlay { overlay? } else { base };
            let stream = index.streams.iter().position(|k| *k == (w.source, w.slot))?;
            let start = index.position_of_seq(stream, w.first_seq)?;
            (start + length <= index.stream_len(stream)).then_some(WindowStart { overlay: w.overlay, stream, start })
        })
        .collect()
}
