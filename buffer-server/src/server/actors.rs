//! Actors: registration (a dataset opened or created for each), the step stream's handshake,
//! ingest into the dataset's open chunk, and the chunk written (a step is acknowledged once it is).
use super::*;

impl BufferServer {
    pub(super) fn register(&mut self, reg: ActorRegistration) -> Result<Reply, ServerError> {
        if !valid_name(&reg.actor) || !valid_name(&reg.dataset) {
            return Ok(error(
                ErrorCode::Malformed,
                format!("actor {:?} / dataset {:?}: names must be 1-64 characters of a-z, A-Z, 0-9, '_' or '-'", reg.actor, reg.dataset),
            ));
        }
        if !self.datasets.contains_key(&reg.dataset) {
            let fresh = DatasetMeta {
                name: reg.dataset.clone(),
                env: reg.env.clone(),
                obs: reg.obs.clone(),
                action: reg.action.clone(),
                sources: vec![],
                render: reg.render.clone(),
                run: ProducingRun { namespace: self.transport.namespace().to_string(), run_dir: self.config.experiment.run_dir.display().to_string() },
                regime: None,
                steps: 0,
                episodes: 0,
                next_seq: Default::default(),
            };
            if let Err(e) = self.open_dataset(&reg.dataset, Some(fresh)) {
                // A damaged dataset is refused to its producer; the server serves on.
                tracing::error!(dataset = %reg.dataset, actor = %reg.actor, error = %e, "cannot open the dataset");
                return Ok(error(ErrorCode::UnknownDataset, format!("dataset {:?}: {e}", reg.dataset)));
            }
        }
        let ds = self.datasets.get_mut(&reg.dataset).expect("inserted above");
        let images = matches!(reg.obs, ObsSpec::Image { .. });
        if ds.meta.env != reg.env || ds.meta.obs != reg.obs || ds.meta.action != reg.action || (images && ds.meta.render != reg.render) {
            return Ok(error(
                ErrorCode::UnknownDataset,
                format!(
                    "dataset {:?} holds {} {:?} data (render {:?}); actor {:?} produces {} {:?} (render {:?}): use another dataset name",
                    reg.dataset, ds.meta.env, ds.meta.obs, ds.meta.render, reg.actor, reg.env, reg.obs, reg.render
                ),
            ));
        }
        let source = match ds.meta.sources.iter().position(|s| s == &reg.actor) {
            Some(i) => i,
            None => {
                ds.meta.sources.push(reg.actor.clone());
                ds.save_meta()?;
                ds.meta.sources.len() - 1
            }
        } as u16;
        let ds = &self.datasets[&reg.dataset];
        let ns = self.transport.namespace().clone();
        let service = ns.service(&services::actor_steps(&reg.actor));
        let pending = PendingReader::start(&self.transport, &service, &services::actor_process(&reg.actor), &StreamOptions::default(), HANDSHAKE_TIMEOUT)?;
        if self.actors.contains_key(&reg.actor) {
            tracing::warn!(actor = %reg.actor, "actor registered again (restarted?): reconnecting its stream");
        }
        let slots = reg.slots as usize;
        let dataset = reg.dataset.clone();
        let next_seq: Vec<u64> = (0..reg.slots).map(|slot| ds.next_seq.get(&(source, slot)).copied().unwrap_or(0)).collect();
        self.actors.insert(
            reg.actor.clone(),
            Actor {
                registration: reg.clone(),
                source,
                stream: Some(ActorStream::Connecting(pending)),
                next_seq: next_seq.clone(),
                acknowledged: next_seq.clone(),
            },
        );
        self.metrics.actors.set(self.actors.len() as i64);
        if reg.leasable {
            let ended = self.leases.add_actor(&reg, Instant::now());
            self.lease_ends(&ended);
        }
        tracing::info!(actor = %reg.actor, slots, env = %reg.env, dataset = %dataset, leasable = reg.leasable, "actor registered");
        Ok(Reply::Registered { actor: reg.actor, dataset, next_seq })
    }

    pub(super) fn unregister(&mut self, actor: &str, published: &[u64]) -> Result<Reply, ServerError> {
        if !self.actors.contains_key(actor) {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?} is not registered")));
        }
        // The actor published only after its handshake was answered, so the welcome is waiting for
        // us even if this turn has not polled it yet: finish the handshake first.
        let deadline = std::time::Instant::now() + HANDSHAKE_TIMEOUT;
        while matches!(self.actors.get(actor).and_then(|a| a.stream.as_ref()), Some(ActorStream::Connecting(_))) {
            if std::time::Instant::now() > deadline {
                break;
            }
            if !self.advance_handshake(actor)? {
                self.transport.wait(Duration::from_millis(10))?;
            }
        }
        if !self.actors.contains_key(actor) {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?}: its step stream failed before it unregistered")));
        }
        // Everything the actor published before asking is already in our stream buffer.
        self.drain_actor(actor, usize::MAX)?;
        let Some(dataset) = self.actors.get(actor).map(|a| a.registration.dataset.clone()) else {
            return Ok(error(ErrorCode::UnknownActor, format!("actor {actor:?}: its step stream failed while draining")));
        };
        let sync = self.config.buffer.fsync != FsyncPolicy::Never;
        self.write_chunk(&dataset, sync)?;
        if let Some(ds) = self.datasets.get_mut(&dataset) {
            ds.save_meta()?;
        }
        let a = self.actors.remove(actor).expect("checked above");
        self.metrics.actors.set(self.actors.len() as i64);
        let ended = self.leases.remove_actor(actor);
        self.lease_ends(&ended);
        if a.acknowledged.as_slice() != published {
            tracing::error!(actor, ?published, acknowledged = ?a.acknowledged, "actor published steps that were not stored");
        }
        tracing::info!(actor, acknowledged = ?a.acknowledged, "actor unregistered");
        Ok(Reply::Unregistered { actor: actor.to_owned(), acknowledged: a.acknowledged })
    }

    pub(super) fn advance_handshake(&mut self, name: &str) -> Result<bool, ServerError> {
        let actor = self.actors.get_mut(name).expect("caller iterates registered actors");
        let Some(ActorStream::Connecting(_)) = &actor.stream else { return Ok(false) };
        let Some(ActorStream::Connecting(pending)) = actor.stream.take() else { unreachable!() };
        match pending.poll(&self.transport) {
            Ok(Polled::Ready(reader)) => {
                tracing::info!(actor = name, first = reader.first_promised(), "step stream connected");
                actor.stream = Some(ActorStream::Reading(reader));
                Ok(true)
            }
            Ok(Polled::Pending(p)) => {
                actor.stream = Some(ActorStream::Connecting(p));
                Ok(false)
            }
            Err(e) => {
                tracing::error!(actor = name, error = %e, "step stream handshake failed; dropping the actor");
                self.actors.remove(name);
                self.metrics.actors.set(self.actors.len() as i64);
                let ended = self.leases.remove_actor(name);
                self.lease_ends(&ended);
                Ok(true)
            }
        }
    }

    /// Moves up to `limit` frames of one actor's stream into its dataset, writing chunks as they
    /// fill. Returns frames handled. A broken stream drops the actor (logged); the server goes on.
    pub(super) fn drain_actor(&mut self, name: &str, limit: usize) -> Result<usize, ServerError> {
        let mut handled = 0;
        while handled < limit {
            let (n, full) = match self.drain_until_full(name, limit - handled) {
                Ok(v) => v,
                Err(ServerError::Store(e)) => return Err(e.into()),
                Err(e) => {
                    tracing::error!(actor = name, error = %e, "step stream failed; dropping the actor");
                    self.actors.remove(name);
                    self.metrics.actors.set(self.actors.len() as i64);
                    let ended = self.leases.remove_actor(name);
                    self.lease_ends(&ended);
                    return Ok(handled);
                }
            };
            handled += n;
            if !full {
                break;
            }
            let dataset = self.actors[name].registration.dataset.clone();
            self.write_chunk(&dataset, false)?;
        }
        Ok(handled)
    }

    /// Appends frames until the chunk is full, the stream is empty or `limit` is reached.
    /// Returns (frames handled, chunk full).
    /// A failed stream is a [`ServerError::Transport`]; failed storage a [`ServerError::Store`].
    fn drain_until_full(&mut self, name: &str, limit: usize) -> Result<(usize, bool), ServerError> {
        let Some(actor) = self.actors.get_mut(name) else { return Ok((0, false)) };
        let Some(ActorStream::Reading(reader)) = &mut actor.stream else { return Ok((0, false)) };
        let ds = self.datasets.get_mut(&actor.registration.dataset).expect("registered actors have a dataset");
        let mut handled = 0;
        while handled < limit {
            let Some(frame) = reader.try_recv()? else { break };
            handled += 1;
            let header = *frame.header();
            let step = match (header.validate(frame.payload().len()), StepView::decode(frame.payload())) {
                (Ok(PayloadKind::Step), Ok(step)) if (step.meta.slot as usize) < actor.next_seq.len() => step,
                (kind, step) => {
                    self.metrics.invalid.inc();
                    tracing::warn!(actor = name, ?kind, step = ?step.err(), "dropped a record that is not a valid step of this actor");
                    continue;
                }
            };
            if step.meta.flags & step_flags::EVAL != 0 {
                self.metrics.eval_skipped.inc();
                continue;
            }
            let slot = step.meta.slot as usize;
            let expected = actor.next_seq[slot];
            if header.seq < expected {
                self.metrics.duplicates.inc();
                tracing::warn!(actor = name, slot, seq = header.seq, expected, "dropped a duplicate step");
                continue;
            }
            if header.seq > expected {
                self.metrics.gaps.inc_by(header.seq - expected);
                tracing::error!(actor = name, slot, seq = header.seq, expected, "gap in a slot's steps");
            }
            actor.next_seq[slot] = header.seq + 1;
            ds.next_seq.insert((actor.source, slot as u32), header.seq + 1);
            self.metrics.received.inc();
            if ds.writer.append(actor.source, slot as u32, &header, frame.payload())? {
                return Ok((handled, true));
            }
        }
        Ok((handled, false))
    }

    /// Writes the dataset's buffered chunk and acknowledges its records.
    pub(super) fn write_chunk(&mut self, dataset: &str, durable: bool) -> Result<(), ServerError> {
        let Some(ds) = self.datasets.get_mut(dataset) else { return Ok(()) };
        let durable = durable || self.config.buffer.fsync == FsyncPolicy::Chunk;
        let written = ds.writer.write_chunk(durable)?;
        if !written.is_empty() {
            ds.index.add(&written);
            if ds.meta_saved.elapsed() >= META_SAVE_EVERY {
                ds.save_meta()?;
            }
            self.metrics.acknowledged.inc_by(written.len() as u64);
            self.metrics.dataset_steps.with_label_values(&[dataset]).set(ds.index.len as i64);
            // The written records say which producer slots are now durable up to which seq.
            for a in self.actors.values_mut().filter(|a| a.registration.dataset == dataset) {
                for r in written.iter().filter(|r| r.source == a.source) {
                    if let Some(ack) = a.acknowledged.get_mut(r.slot as usize) {
                        *ack = (*ack).max(r.seq + 1);
                    }
                }
            }
        }
        Ok(())
    }

    /// Writes the open chunk of every dataset whose train leases all ended [`FLUSH_AFTER`] ago.
    pub(super) fn flush_ended(&mut self) -> Result<bool, ServerError> {
        let now = Instant::now();
        for dataset in self.leases.take_ended_train() {
            self.to_flush.insert(dataset, now);
        }
        let due: Vec<String> = self.to_flush.iter().filter(|(_, t)| now.duration_since(**t) >= FLUSH_AFTER).map(|(d, _)| d.clone()).collect();
        for dataset in &due {
            self.to_flush.remove(dataset);
            if self.leases.trains_into(dataset) {
                continue;
            }
            let buffered = self.datasets.get(dataset).map_or(0, |d| d.writer.buffered());
            if buffered > 0 {
                self.write_chunk(dataset, self.config.buffer.fsync != FsyncPolicy::Never)?;
                if let Some(ds) = self.datasets.get_mut(dataset) {
                    ds.save_meta()?;
                }
                tracing::info!(dataset, steps = buffered, "the dataset's train leases ended: its open chunk is written");
            }
        }
        Ok(!due.is_empty())
    }
}
