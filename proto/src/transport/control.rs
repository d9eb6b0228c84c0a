//! Control: request–response of msgpack bytes between processes, with the requester's inbox.

use super::*;

/// Serves msgpack control requests ([`crate::control`]) on one service.
pub struct ControlServer {
    service: String,
    server: Server<Ipc, [u8], (), [u8], ()>,
}

/// A request being handled: its bytes, and where to answer.
pub struct ControlCall {
    service: String,
    request: iceoryx2::active_request::ActiveRequest<Ipc, [u8], (), [u8], ()>,
}

pub(super) fn control_service(transport: &Transport, service: &str) -> Result<ControlFactory, TransportError> {
    transport
        .node()
        .service_builder(&service_name(service)?)
        .request_response::<[u8], [u8]>()
        .max_clients(64)
        .max_servers(1)
        .max_active_requests_per_client(4)
        .open_or_create()
        .map_err(|e| setup("control service", service, e))
}

/// Requests carry `inbox name (1 byte length + bytes)` in front of the msgpack body.
pub(super) fn split_inbox(bytes: &[u8]) -> Option<(&str, &[u8])> {
    let (&len, rest) = bytes.split_first()?;
    let len = len as usize;
    if rest.len() < len {
        return None;
    }
    let inbox = std::str::from_utf8(&rest[..len]).ok()?;
    Some((inbox, &rest[len..]))
}

impl ControlServer {
    pub fn create(transport: &Transport, service: &str) -> Result<Self, TransportError> {
        let server = control_service(transport, service)?
            .server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| {
                setup("control server", service, format!("{e:?} (only one server may serve it: is another buffer-server running in this namespace?)"))
            })?;
        Ok(Self { service: service.to_owned(), server })
    }

    /// The next pending request, if any (never blocks).
    pub fn try_recv(&self) -> Result<Option<ControlCall>, TransportError> {
        let request = self.server.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })?;
        Ok(request.map(|request| ControlCall { service: self.service.clone(), request }))
    }
}

impl ControlCall {
    /// The msgpack body of the request (`None` if the framing itself is broken).
    pub fn body(&self) -> Option<&[u8]> {
        split_inbox(self.request.payload()).map(|(_, b)| b)
    }

    /// Sends the reply bytes and wakes the requester.
    pub fn reply(self, transport: &Transport, bytes: &[u8]) -> Result<(), TransportError> {
        let inbox = split_inbox(self.request.payload()).map(|(i, _)| i.to_owned());
        let service = &self.service;
        let loan =
            self.request.loan_slice_uninit(bytes.len()).map_err(|e| TransportError::Send { service: service.clone(), detail: format!("loan: {e:?}") })?;
        loan.write_from_slice(bytes).send().map_err(|e| TransportError::Send { service: service.clone(), detail: format!("{e:?}") })?;
        if let Some(inbox) = inbox {
            transport.notify(&inbox);
        }
        Ok(())
    }
}

/// Sends msgpack control requests and waits for the answers.
pub struct ControlClient {
    service: String,
    server_process: String,
    client: Client<Ipc, [u8], (), [u8], ()>,
    /// How long a call waits for a server to appear before it fails with
    /// [`TransportError::NoServer`] (`None`: until its timeout).
    fail_without_server: Option<Duration>,
}

impl ControlClient {
    /// Opens the control service `service`, served by process `server_process`.
    pub fn create(transport: &Transport, service: &str, server_process: &str) -> Result<Self, TransportError> {
        let client = control_service(transport, service)?
            .client_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| setup("control client", service, e))?;
        Ok(Self { service: service.to_owned(), server_process: server_process.to_owned(), client, fail_without_server: None })
    }

    /// For a client that already knows the server: a call rides out an outage of the server
    /// (its timeout does not run while no live server is there; a request the dead server took is
    /// sent again to the one that replaces it) and fails with [`TransportError::NoServer`] once no
    /// live server has been there for `after` (at least 200 ms). An actor uses a second (a server
    /// that is gone is news to act on at once), a learner the time a restart may take.
    pub fn fail_without_server(mut self, after: Duration) -> Self {
        self.fail_without_server = Some(after);
        self
    }

    /// Sends `body` (msgpack) and waits up to `timeout` for the reply bytes. The request is resent
    /// while no server is connected yet (the server may still be starting) and when the server
    /// that took it died without replying.
    pub fn call(&self, transport: &Transport, body: &[u8], timeout: Duration) -> Result<Vec<u8>, TransportError> {
        let inbox = transport.process().as_bytes();
        let mut framed = Vec::with_capacity(1 + inbox.len() + body.len());
        framed.push(inbox.len() as u8);
        framed.extend_from_slice(inbox);
        framed.extend_from_slice(body);
        let mut deadline = Instant::now() + timeout;
        let mut no_server_since: Option<Instant> = None;
        'send: loop {
            self.client.update_connections().map_err(|e| setup("control connection", &self.service, e))?;
            let pending = self
                .client
                .loan_slice_uninit(framed.len())
                .map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("loan: {e:?}") })?
                .write_from_slice(&framed)
                .send()
                .map_err(|e| TransportError::Send { service: self.service.clone(), detail: format!("{e:?}") })?;
            transport.notify(&self.server_process);
            let mut check_at = Instant::now() + Duration::from_millis(200);
            loop {
                let check = Instant::now() >= check_at;
                if check {
                    check_at = Instant::now() + Duration::from_millis(200);
                    // A server that died holds our request until its node is cleaned up and the
                    // client lets go of its connection; then the request is lost (a restarted
                    // server never saw it) and goes out again.
                    transport.cleanup_dead_nodes();
                    self.client.update_connections().map_err(|e| setup("control connection", &self.service, e))?;
                }
                // Read before the reply: a server lets go of a request once it has replied.
                let connected = pending.is_connected();
                if let Some(resp) = pending.receive().map_err(|e| TransportError::Receive { service: self.service.clone(), detail: format!("{e:?}") })? {
                    return Ok(resp.payload().to_vec());
                }
                let now = Instant::now();
                if now >= deadline {
                    return Err(timeout_error("a control reply", self.service.clone(), transport, timeout));
                }
                if check {
                    let served = connected && (self.fail_without_server.is_none() || transport.process_alive(&self.server_process));
                    if served {
                        no_server_since = None;
                    } else {
                        // Waiting for a server that is not there: Ctrl-C ends the wait at once
                        // (a call to a live server, e.g. a lease given back at shutdown, goes on).
                        if transport.termination_requested() {
                            return Err(TransportError::Terminated);
                        }
                        let since = *no_server_since.get_or_insert(now);
                        if let Some(after) = self.fail_without_server {
                            if now - since >= after {
                                return Err(TransportError::NoServer {
                                    service: self.service.clone(),
                                    process: self.server_process.clone(),
                                    namespace: transport.namespace().to_string(),
                                });
                            }
                            // The server's time to answer starts when one is back.
                            deadline = deadline.max(now + timeout);
                        }
                        if !connected {
                            continue 'send;
                        }
                    }
                }
                transport.wait((deadline - now).min(Duration::from_millis(50)))?;
            }
        }
    }
}
