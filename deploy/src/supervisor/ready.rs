//! When a started process counts as ready: polled on the buffer-server's control service.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use proto::control::{self, Reply, Request};
use proto::names::{services, Namespace};
use proto::transport::{ControlClient, Transport};

use super::Ready;

/// Sets its flag when dropped.
pub(super) struct CancelOnDrop(pub(super) Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Blocks until `ready` holds, `timeout` passes or `cancel` is set (polling the buffer-server's
/// control service; the supervisor's own signal handling is left alone).
pub(super) fn probe_ready(ns: &Namespace, ready: &Ready, timeout: Duration, cancel: &AtomicBool) -> Result<(), String> {
    if *ready == Ready::Started {
        return Ok(());
    }
    let t = Transport::open_leaving_signals(ns, &format!("supervisor-{}", std::process::id())).map_err(|e| e.to_string())?;
    let client = ControlClient::create(&t, &ns.service(services::BUFFER_CONTROL), services::BUFFER_SERVER_PROCESS).map_err(|e| e.to_string())?;
    let deadline = Instant::now() + timeout;
    let mut last = String::from("no answer yet");
    let mut id = 0;
    while Instant::now() < deadline {
        if cancel.load(Ordering::Relaxed) {
            return Err("the start was called off".into());
        }
        id += 1;
        let request = match ready {
            Ready::ServerAnswers => Request::Ping,
            Ready::ActorRegistered(actor) => Request::Acknowledged { actor: actor.clone() },
            Ready::Started => unreachable!("answered above"),
        };
        match client.call(&t, &control::encode(id, &request), Duration::from_secs(1)).map(|b| control::decode::<Reply>(&b).map(|e| e.body)) {
            Ok(Ok(Reply::Pong)) if *ready == Ready::ServerAnswers => return Ok(()),
            Ok(Ok(Reply::Acknowledged { .. })) => return Ok(()),
            Ok(Ok(other)) => last = format!("the buffer-server answered {other:?}"),
            Ok(Err(e)) => last = format!("an unreadable reply: {e}"),
            Err(e) => last = e.to_string(),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err(format!("not within {:?} ({last})", timeout))
}
