//! Control requests of remote actors: each goes to the buffer-server through its actor's stand-in,
//! as sent; the replies are read on the way back for what the stand-in must do (a registration
//! opens the step stream, a poll names the lease holders whose actions to read).
use super::*;

impl Home {
    /// Takes a control request: answered now, or once the frames its actor sent before it are
    /// passed on (the request carries their count), in [`Home::answer_deferred`].
    pub(super) fn take_control(&mut self, q: Query) {
        let key = q.key_expr().as_str().to_owned();
        let host = Keys::host_of(&key).unwrap_or("").to_owned();
        let bytes = q.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
        self.deferred.push(Deferred { query: q, host, bytes });
        self.answer_deferred();
    }

    /// Answers the requests whose preceding frames have all been passed on.
    pub(super) fn answer_deferred(&mut self) {
        let mut i = 0;
        while i < self.deferred.len() {
            let d = &self.deferred[i];
            let waiting = self.hosts.get(&d.host).is_some_and(|h| d.epoch() == Some(h.epoch) && h.expected_up < d.after());
            if waiting {
                i += 1;
                continue;
            }
            let d = self.deferred.swap_remove(i);
            // The server reads the steps sent before the request before it answers it.
            self.wake_readers(false);
            let answer = self.control_answer(&d.host, &d.bytes);
            if let Err(e) = d.query.reply(d.query.key_expr().clone(), protocol::encode(&answer)).wait() {
                tracing::warn!(host = d.host, error = %e, "could not answer a control request");
            }
        }
    }

    fn control_answer(&mut self, host: &str, bytes: &[u8]) -> ControlAnswer {
        let linked = bytes.len() >= 16 && self.hosts.get(host).is_some_and(|h| h.epoch.to_le_bytes() == bytes[..8]);
        if !linked {
            return ControlAnswer::NotLinked;
        }
        self.metrics.control_calls.inc();
        let body = &bytes[16..];
        let envelope = match control::decode::<Request>(body) {
            Ok(e) => e,
            Err(e) => {
                tracing::warn!(host, error = %e, "dropped a malformed control request from the remote host");
                return refusal(0, ErrorCode::Malformed, format!("the bridge could not read the request: {e}"));
            }
        };
        let id = envelope.id;
        let actor = match &envelope.body {
            Request::RegisterActor(reg) => match self.stand_in(host, reg) {
                Ok(()) => reg.actor.clone(),
                Err(why) => return refusal(id, ErrorCode::Malformed, why),
            },
            Request::UnregisterActor { actor, .. } | Request::Acknowledged { actor } | Request::ActorPoll { actor } => actor.clone(),
            Request::LeaseRelease { lease_id } => match self.hosts[host].proxies.iter().find(|(_, p)| p.leases.contains_key(lease_id)) {
                Some((actor, _)) => actor.clone(),
                None => return refusal(id, ErrorCode::UnknownLease, format!("lease {lease_id} is not held by an actor of host {host:?}")),
            },
            other => {
                let what = format!("{other:?}");
                let name = what.split(['(', ' ', '{']).next().unwrap_or("");
                return refusal(
                    id,
                    ErrorCode::Malformed,
                    format!("the bridge carries actors' requests only, not {name}: run learners on the buffer-server's host"),
                );
            }
        };
        let Some(proxy) = self.hosts.get_mut(host).and_then(|h| h.proxies.get_mut(&actor)) else {
            return refusal(id, ErrorCode::UnknownActor, format!("actor {actor:?} has not registered through host {host:?}'s bridge"));
        };
        match proxy.client.call(&proxy.transport, body, SERVER_CALL_TIMEOUT) {
            Ok(reply) => {
                proxy.read_reply(&reply);
                if matches!(envelope.body, Request::UnregisterActor { .. })
                    && matches!(control::decode::<Reply>(&reply).map(|e| e.body), Ok(Reply::Unregistered { .. }))
                {
                    self.hosts.get_mut(host).expect("linked").proxies.remove(&actor);
                    tracing::info!(host, actor, "remote actor unregistered: its stand-in is closed");
                }
                ControlAnswer::Reply(reply)
            }
            Err(e) => {
                tracing::warn!(host, actor, error = %e, "the buffer-server did not answer a remote actor's request");
                ControlAnswer::NoServer(e.to_string())
            }
        }
    }

    /// Opens (or keeps) the stand-in of a registering actor.
    fn stand_in(&mut self, host: &str, reg: &proto::control::ActorRegistration) -> Result<(), String> {
        proto::names::check_name("actor", &reg.actor)?;
        let taken = self.hosts.iter().find(|(h, hst)| h.as_str() != host && hst.proxies.contains_key(&reg.actor));
        if let Some((other, _)) = taken {
            return Err(format!("actor {:?} is already linked through host {other:?}: give each actor its own id", reg.actor));
        }
        let max_payload = wire::max_step_payload(reg.obs.bytes(), reg.action.values());
        let h = self.hosts.get_mut(host).expect("linked");
        if let Some(p) = h.proxies.get(&reg.actor) {
            if p.max_payload() >= max_payload {
                return Ok(());
            }
            h.proxies.remove(&reg.actor);
        }
        let proxy = Proxy::open(&self.ns, &reg.actor, max_payload).map_err(|e| format!("the bridge cannot stand in for actor {:?}: {e}", reg.actor))?;
        tracing::info!(host, actor = %reg.actor, env = %reg.env, slots = reg.slots, "remote actor registering: stand-in opened");
        h.proxies.insert(reg.actor.clone(), proxy);
        Ok(())
    }
}

fn refusal(id: u64, code: ErrorCode, message: String) -> ControlAnswer {
    ControlAnswer::Reply(control::encode(id, &Reply::Error(ErrorReply { code, message })))
}

impl Proxy {
    fn open(ns: &Namespace, actor: &str, max_payload: usize) -> Result<Self, TransportError> {
        let transport = Transport::open_leaving_signals(ns, &services::actor_process(actor))?;
        let writer = StreamWriter::create(&transport, &ns.service(&services::actor_steps(actor)), StreamOptions { max_payload, ..StreamOptions::default() })?;
        let client = ControlClient::create(&transport, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS)?
            .fail_without_server(Duration::from_secs(1));
        Ok(Self { transport, writer, unflushed: false, client, leases: HashMap::new(), actions: HashMap::new() })
    }

    fn max_payload(&self) -> usize {
        self.writer.max_payload()
    }

    /// A poll's reply lists the actor's live leases: read their holders' actions.
    fn read_reply(&mut self, reply: &[u8]) {
        let Ok(Reply::Assignments { leases }) = control::decode::<Reply>(reply).map(|e| e.body) else { return };
        self.leases = leases.iter().map(|a| (a.lease_id, a.learner.clone())).collect();
        for a in &leases {
            if self.actions.contains_key(&a.learner) {
                continue;
            }
            let service = self.transport.namespace().service(&services::learner_actions(&a.learner));
            let holder = services::learner_process(&a.learner);
            match PendingReader::start(&self.transport, &service, &holder, &StreamOptions::for_actions(), Duration::from_secs(30)) {
                Ok(p) => {
                    self.actions.insert(a.learner.clone(), Incoming::Connecting(p));
                }
                Err(e) => tracing::warn!(learner = %a.learner, error = %e, "cannot read the lease holder's actions"),
            }
        }
    }
}
