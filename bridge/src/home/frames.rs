//! Frames across the link: remote steps into their stand-ins' streams, lease holders' actions down
//! to the remote host, and the beats that keep a link (or end it).
use super::*;

impl Home {
    /// A batch of remote step frames: each into its actor's stand-in stream, in order, or the
    /// link is re-made.
    pub(super) fn step_up(&mut self, sample: &Sample) {
        let host = Keys::host_of(sample.key_expr().as_str()).unwrap_or("").to_owned();
        let bytes = sample.payload().to_bytes();
        for frame in protocol::frames(&bytes) {
            let frame = match frame {
                Ok(f) => f,
                Err(why) => {
                    self.metrics.dropped_frames.inc();
                    tracing::warn!(host, reason = %why, "dropped a frame from the remote host");
                    return;
                }
            };
            if !self.step_frame(&host, &frame) {
                return;
            }
        }
    }

    /// One remote step; `false` when the rest of its batch is to be dropped.
    fn step_frame(&mut self, host: &str, frame: &FrameEnvelope<'_>) -> bool {
        let Some(h) = self.hosts.get_mut(host) else {
            self.metrics.dropped_frames.inc();
            tracing::debug!(host, "dropped a frame of a host that is not linked");
            return false;
        };
        if frame.epoch != h.epoch {
            self.metrics.dropped_frames.inc();
            return false;
        }
        if frame.n != h.expected_up {
            let why = format!("frame {} came where {} was due: frames were lost in the link", frame.n, h.expected_up);
            self.unlink(host, &why);
            return false;
        }
        h.expected_up += 1;
        let kind = frame.header.validate(frame.payload.len());
        let Some(proxy) = h.proxies.get_mut(frame.actor) else {
            self.metrics.dropped_frames.inc();
            tracing::warn!(host, actor = frame.actor, "dropped a frame of an actor that has not registered through this host");
            return true;
        };
        if !matches!(kind, Ok(PayloadKind::Step)) {
            self.metrics.dropped_frames.inc();
            tracing::warn!(host, actor = frame.actor, ?kind, "dropped a frame that is not a step");
            return true;
        }
        proxy.unflushed = true;
        self.unflushed_since.get_or_insert_with(Instant::now);
        match proxy.writer.publish(&proxy.transport, PayloadKind::Step, frame.header.seq, frame.payload) {
            Ok(_) => self.metrics.steps_forwarded.inc(),
            Err(e) => tracing::warn!(host, actor = frame.actor, error = %e, "could not publish a remote step here"),
        }
        true
    }

    /// Lease holders' actions for remote actors: down their host's link.
    pub(super) fn actions_down(&mut self) {
        for h in self.hosts.values_mut() {
            for (actor, p) in h.proxies.iter_mut() {
                if let Err(e) = p.writer.accept_readers(&p.transport) {
                    tracing::warn!(actor, error = %e, "stand-in could not accept a reader");
                }
                let mut broken = Vec::new();
                for (learner, stream) in p.actions.iter_mut() {
                    if let Err(e) =
                        forward_actions(stream, &p.transport, &p.leases, h.epoch, &mut h.sent_down, &h.down, actor, learner, &self.metrics.actions_forwarded)
                    {
                        tracing::warn!(actor, learner, error = %e, "lost the lease holder's action stream");
                        broken.push(learner.clone());
                    }
                }
                for l in broken {
                    p.actions.remove(&l);
                }
            }
        }
    }

    /// Beats of the hosts read (an epoch of 0 to hosts that beat unlinked); silent hosts unlinked.
    pub(super) fn beat(&mut self) {
        while let Ok(Some(sample)) = self.beats.try_recv() {
            let host = Keys::host_of(sample.key_expr().as_str()).unwrap_or("").to_owned();
            let Ok(beat) = protocol::decode::<Beat>(&sample.payload().to_bytes(), "beat") else { continue };
            match self.hosts.get_mut(&host) {
                Some(h) if h.epoch == beat.epoch => h.last_beat = Instant::now(),
                _ => self.put_beat(&host, 0),
            }
        }
        let now = Instant::now();
        let silent: Vec<String> =
            self.hosts.iter().filter(|(_, h)| now.duration_since(h.last_beat) > self.link_timeout).map(|(name, _)| name.clone()).collect();
        for host in silent {
            let why = format!("no beat for {:?}", self.link_timeout);
            self.unlink(&host, &why);
        }
    }

    /// The linked hosts' beats (sent by the beat thread).
    pub(super) fn beat_linked(&self) {
        self.beater.set(self.hosts.iter().map(|(name, h)| (Keys::new(&self.ns, name).key("beat-a"), h.epoch)).collect());
    }

    fn put_beat(&self, host: &str, epoch: u64) {
        let key = Keys::new(&self.ns, host).key("beat-a");
        if let Err(e) = crate::protocol::beat(&self.session, key, &Beat { epoch }) {
            tracing::debug!(host, error = %e, "could not send a beat");
        }
    }
}

/// Forwards the waiting actions of one holder's stream that belong to the actor's leases.
#[allow(clippy::too_many_arguments)]
fn forward_actions(
    stream: &mut Incoming,
    transport: &Transport,
    leases: &HashMap<u64, String>,
    epoch: u64,
    sent: &mut u64,
    down: &Publisher<'static>,
    actor: &str,
    learner: &str,
    forwarded: &prometheus::IntCounter,
) -> Result<(), BridgeError> {
    if !stream.advance(transport)? {
        return Ok(());
    }
    let mut batch = protocol::Batch::default();
    while let Some(frame) = stream.try_recv()? {
        let Ok(action) = ActionView::decode(frame.payload()) else { continue };
        if !leases.contains_key(&action.meta.lease_id) {
            continue;
        }
        if let Some(full) = batch.push(&FrameEnvelope { epoch, n: *sent, actor, learner, header: *frame.header(), payload: frame.payload() }) {
            down.put(full).wait().map_err(|e| BridgeError::zenoh("sending actions down", e))?;
        }
        *sent += 1;
        forwarded.inc();
    }
    if !batch.is_empty() {
        down.put(batch.take()).wait().map_err(|e| BridgeError::zenoh("sending actions down", e))?;
    }
    Ok(())
}
