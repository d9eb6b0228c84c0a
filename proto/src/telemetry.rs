//! Tracing set-up and the Prometheus `/metrics` endpoint every process serves.
//!
//! Logs go to stderr through `tracing`, filtered by `RUST_LOG` when it is set and by the
//! config's `telemetry.log` otherwise ([`init_tracing`]).
//!
//! Each process registers its metrics in one [`prometheus::Registry`] and serves it on
//! `http://127.0.0.1:<port>/metrics` ([`serve_metrics`]), where the deploy's Prometheus scrapes it.
//!
//! # Metric names
//!
//! Names follow `<crate>_<name>_<unit>[_total]` ([`metric_name`]):
//!
//! - `<crate>` is the crate that emits the metric, with `-` written as `_` (`buffer_server`);
//! - `<name>` says what is measured (`inserted`, `train_step`);
//! - `<unit>` is a plural base unit (`steps`, `bytes`, `seconds`, `batches`), left out only for
//!   ratios and other unitless gauges;
//! - counters, and only counters, end in `_total`.
//!
//! So `buffer_server_inserted_steps_total` counts stored steps and `learner_train_step_seconds`
//! is a histogram of train-step durations. Metrics are updated once per batch or chunk, not per
//! step, so that recording them costs nothing measurable.

use std::io::{self, IsTerminal};
use std::net::{Ipv4Addr, SocketAddr, TcpListener as StdTcpListener};
use std::thread::JoinHandle;
use std::time::Duration;

use prometheus::{Encoder, Registry, TextEncoder};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::oneshot;
use tracing::{debug, info, warn};
use tracing_subscriber::EnvFilter;

/// The longest request head the endpoint reads; a scrape's is a few hundred bytes.
const MAX_HEAD_BYTES: usize = 8 * 1024;

/// How long one connection may take to send its request head, so a stalled client cannot hold
/// a task forever.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// Why the metrics endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The port could not be bound, usually because another process holds it.
    #[error(
        "cannot serve metrics on 127.0.0.1:{port}: {source}; choose another port in [telemetry], \
         or 0 to let the OS pick a free one"
    )]
    Bind {
        /// The port asked for.
        port: u16,
        /// What the OS said.
        source: io::Error,
    },
    /// The server's thread or its tokio runtime could not be started.
    #[error("cannot start the metrics server for {process}: {source}")]
    Start {
        /// The process the server was for.
        process: String,
        /// What failed.
        source: io::Error,
    },
    /// The resolved config could not be kept beside the run.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The endpoint's address could not be written where tests and Prometheus look for it.
    #[error("cannot write the metrics address of {process} into {}: {source}", dir.display())]
    Address { process: String, dir: std::path::PathBuf, source: io::Error },
}

/// What every serving process (buffer-server, actor, learner) does first: logs at the config's
/// `telemetry.log` (or `RUST_LOG`), keeps the config it resolved in the run folder
/// (`config.<process>.resolved.toml`), serves `registry` on `port` and writes the endpoint's
/// address for tests and Prometheus (`metrics-<process>.addr`, `telemetry.prometheus_targets`).
/// Hold the returned server for the life of the process.
pub fn start(config: &crate::config::Config, process: &str, registry: Registry, port: u16) -> Result<MetricsServer, TelemetryError> {
    init_tracing(&config.telemetry.log);
    let run_dir = &config.experiment.run_dir;
    config.write_resolved(run_dir, process)?;
    let mut server = serve_metrics(registry, port, process)?;
    server.write_address(run_dir, process, &config.telemetry.prometheus_targets).map_err(|source| TelemetryError::Address {
        process: process.to_owned(),
        dir: run_dir.clone(),
        source,
    })?;
    Ok(server)
}

/// Sets up `tracing` to write to stderr, filtered by `RUST_LOG` if it is set, else by
/// `default_filter` (the config's `telemetry.log`). A second call changes nothing.
pub fn init_tracing(default_filter: &str) {
    init_tracing_to(default_filter, io::stderr);
}

/// [`init_tracing`] with another writer (the supervisor's prints above its live view); colours
/// when stderr is a terminal.
pub fn init_tracing_to<W>(default_filter: &str, writer: W)
where
    W: for<'w> tracing_subscriber::fmt::MakeWriter<'w> + Send + Sync + 'static,
{
    let mut problems = Vec::new();
    let from_env = match std::env::var("RUST_LOG") {
        Ok(directives) if !directives.trim().is_empty() => match EnvFilter::try_new(&directives) {
            Ok(filter) => Some(filter),
            Err(error) => {
                problems.push(format!("ignoring RUST_LOG={directives:?}: {error}"));
                None
            }
        },
        _ => None,
    };
    let filter = from_env.unwrap_or_else(|| {
        EnvFilter::try_new(default_filter).unwrap_or_else(|error| {
            problems.push(format!("ignoring log filter {default_filter:?}, using \"info\": {error}"));
            EnvFilter::new("info")
        })
    });
    let installed = tracing_subscriber::fmt().with_env_filter(filter).with_writer(writer).with_ansi(io::stderr().is_terminal()).try_init().is_ok();
    if installed {
        for problem in problems {
            warn!("{problem}");
        }
    }
}

/// `<crate>_<name>_<unit>[_total]`, the metric naming convention of the module docs; an empty
/// `unit` is left out.
///
/// `metric_name("buffer-server", "inserted", "steps", true)` is
/// `"buffer_server_inserted_steps_total"`.
pub fn metric_name(crate_name: &str, name: &str, unit: &str, counter: bool) -> String {
    let mut metric = crate_name.replace('-', "_");
    for part in [name, unit] {
        if !part.is_empty() {
            metric.push('_');
            metric.push_str(part);
        }
    }
    if counter {
        metric.push_str("_total");
    }
    debug_assert!(
        metric.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_') && metric.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
        "{metric:?} is not a valid Prometheus metric name"
    );
    metric
}

/// A running `/metrics` endpoint; dropping it (or [`MetricsServer::shutdown`]) stops it.
pub struct MetricsServer {
    /// The address actually bound, with the OS's port when port 0 was asked for.
    local_addr: SocketAddr,
    /// Tells the server loop to stop; `None` once sent.
    stop: Option<oneshot::Sender<()>>,
    /// The server thread, joined on shutdown so the port is free when shutdown returns.
    thread: Option<JoinHandle<()>>,
    /// The Prometheus target file written for this endpoint, removed on shutdown.
    targets_file: Option<std::path::PathBuf>,
}

impl MetricsServer {
    /// Writes `127.0.0.1:<port>` to `<dir>/metrics-<process>.addr`, so scrapers and tests can find
    /// an endpoint whose port was picked at random (port 0), and, unless `targets` is empty, the
    /// same endpoint as a Prometheus file-based service-discovery target to
    /// `<targets>/<run>.<process>.json`, labelled with `process` and `run` (the name of `dir`, the
    /// run folder). Prometheus globs only file names, so the targets of all runs share one folder
    /// (`deploy/prometheus.yml` reads `runs/prometheus/*.json`); the file goes when the server does.
    pub fn write_address(&mut self, dir: &std::path::Path, process: &str, targets: &std::path::Path) -> std::io::Result<std::path::PathBuf> {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(format!("metrics-{process}.addr"));
        std::fs::write(&path, self.local_addr().to_string())?;
        if !targets.as_os_str().is_empty() {
            let run = std::fs::canonicalize(dir)?.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let entry = serde_json::json!([{"targets": [self.local_addr().to_string()], "labels": {"process": process, "run": run}}]);
            std::fs::create_dir_all(targets)?;
            // Written whole and renamed into place: Prometheus watches the folder.
            let file = targets.join(format!("{run}.{process}.json"));
            let tmp = targets.join(format!(".{run}.{process}.json.tmp"));
            std::fs::write(&tmp, entry.to_string())?;
            std::fs::rename(&tmp, &file)?;
            self.targets_file = Some(file);
        }
        Ok(path)
    }

    /// The address the endpoint listens on.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Stops serving and waits for the server thread to end.
    pub fn shutdown(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        if let Some(file) = self.targets_file.take() {
            let _ = std::fs::remove_file(file);
        }
        if let Some(stop) = self.stop.take() {
            // An error means the loop already ended, which is what we want.
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            if thread.join().is_err() {
                warn!(addr = %self.local_addr, "the metrics server thread panicked");
            }
        }
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

/// Serves `registry` on `http://127.0.0.1:<port>/metrics` (port 0: a free one) from a background
/// thread, until the returned server is dropped. `GET /metrics` answers in Prometheus's text
/// format; other paths get 404, other methods 405, and malformed requests 400.
pub fn serve_metrics(registry: Registry, port: u16, process: &str) -> Result<MetricsServer, TelemetryError> {
    let listener = StdTcpListener::bind((Ipv4Addr::LOCALHOST, port)).map_err(|source| TelemetryError::Bind { port, source })?;
    let start_error = |source| TelemetryError::Start { process: process.to_owned(), source };
    let local_addr = listener.local_addr().map_err(start_error)?;
    listener.set_nonblocking(true).map_err(start_error)?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_io().enable_time().build().map_err(start_error)?;
    let listener = {
        let _context = runtime.enter();
        TcpListener::from_std(listener).map_err(start_error)?
    };
    let (stop, stopped) = oneshot::channel();
    let thread = std::thread::Builder::new()
        .name(format!("{process}-metrics"))
        .spawn(move || runtime.block_on(accept_loop(listener, registry, stopped)))
        .map_err(start_error)?;
    info!(process, url = %format!("http://{local_addr}/metrics"), "serving Prometheus metrics");
    Ok(MetricsServer { local_addr, stop: Some(stop), thread: Some(thread), targets_file: None })
}

async fn accept_loop(listener: TcpListener, registry: Registry, mut stopped: oneshot::Receiver<()>) {
    loop {
        tokio::select! {
            _ = &mut stopped => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let registry = registry.clone();
                    tokio::spawn(async move {
                        if let Err(error) = answer(stream, &registry).await {
                            debug!(%peer, %error, "metrics connection failed");
                        }
                    });
                }
                // Per-connection failures (a peer that reset before accept, too many open
                // files) must not end the endpoint; back off briefly and keep serving.
                Err(error) => {
                    warn!(%error, "metrics endpoint could not accept a connection");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
}

/// Reads one request head, writes one response, and closes the connection.
async fn answer(mut stream: TcpStream, registry: &Registry) -> io::Result<()> {
    let head = match tokio::time::timeout(REQUEST_TIMEOUT, read_head(&mut stream)).await {
        Ok(head) => head?,
        Err(_) => return Ok(()),
    };
    let response = match head.as_deref().and_then(request_line) {
        Some(("GET", "/metrics")) => metrics_response(registry),
        Some(("GET", _)) => response("404 Not Found", "text/plain", b"not found; metrics are at /metrics\n"),
        Some(_) => response("405 Method Not Allowed", "text/plain", b"only GET is served\n"),
        None => response("400 Bad Request", "text/plain", b"malformed request\n"),
    };
    stream.write_all(&response).await?;
    stream.shutdown().await
}

/// The request head up to and including `\r\n\r\n`, or `None` if the peer sent more than
/// [`MAX_HEAD_BYTES`] without one or closed the connection first.
async fn read_head(stream: &mut TcpStream) -> io::Result<Option<Vec<u8>>> {
    let mut head = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let read = stream.read(&mut chunk).await?;
        if read == 0 {
            return Ok(None);
        }
        // Search from just before the new bytes, in case the terminator straddles two reads.
        let from = head.len().saturating_sub(3);
        head.extend_from_slice(&chunk[..read]);
        if let Some(end) = head[from..].windows(4).position(|w| w == b"\r\n\r\n") {
            head.truncate(from + end + 4);
            return Ok(Some(head));
        }
        if head.len() > MAX_HEAD_BYTES {
            return Ok(None);
        }
    }
}

/// The method and path (without query) of an HTTP/1.x request line.
fn request_line(head: &[u8]) -> Option<(&str, &str)> {
    let line_end = head.windows(2).position(|w| w == b"\r\n")?;
    let line = std::str::from_utf8(&head[..line_end]).ok()?;
    let mut parts = line.split(' ');
    let (method, target, version) = (parts.next()?, parts.next()?, parts.next()?);
    if parts.next().is_some() || !version.starts_with("HTTP/1.") || !target.starts_with('/') {
        return None;
    }
    let path = target.split_once('?').map_or(target, |(path, _)| path);
    Some((method, path))
}

fn metrics_response(registry: &Registry) -> Vec<u8> {
    let encoder = TextEncoder::new();
    let mut body = Vec::new();
    match encoder.encode(&registry.gather(), &mut body) {
        Ok(()) => response("200 OK", encoder.format_type(), &body),
        Err(error) => {
            warn!(%error, "cannot encode metrics");
            response("500 Internal Server Error", "text/plain", format!("{error}\n").as_bytes())
        }
    }
}

fn response(status: &str, content_type: &str, body: &[u8]) -> Vec<u8> {
    let mut response = format!("HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len()).into_bytes();
    response.extend_from_slice(body);
    response
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::net::{Shutdown, TcpStream};

    use prometheus::{IntCounter, Opts};

    use super::*;

    /// Sends `request` as is and returns the whole response.
    fn exchange(addr: SocketAddr, request: &[u8]) -> String {
        let mut stream = TcpStream::connect(addr).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        stream.write_all(request).unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).unwrap();
        response
    }

    fn get(addr: SocketAddr, path: &str) -> String {
        exchange(addr, format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
    }

    fn registry_with_counter(value: u64) -> Registry {
        let registry = Registry::new();
        let name = metric_name("proto", "test_scraped", "requests", true);
        let counter = IntCounter::with_opts(Opts::new(name, "requests counted by a test")).unwrap();
        counter.inc_by(value);
        registry.register(Box::new(counter)).unwrap();
        registry
    }

    #[test]
    fn the_endpoint_serves_a_registered_counters_value() {
        let server = serve_metrics(registry_with_counter(42), 0, "test").unwrap();
        let response = get(server.local_addr(), "/metrics");
        assert!(response.starts_with("HTTP/1.1 200 OK\r\n"), "{response}");
        assert!(response.contains("Content-Type: text/plain; version=0.0.4\r\n"), "{response}");
        assert!(response.contains("\nproto_test_scraped_requests_total 42\n"), "{response}");
        let (head, body) = response.split_once("\r\n\r\n").unwrap();
        assert!(head.contains(&format!("Content-Length: {}\r\n", body.len())), "{response}");
    }

    #[test]
    fn the_address_files_name_the_endpoint_for_tests_and_for_prometheus_until_it_stops() {
        let root = std::env::temp_dir().join(format!("tandem-telemetry-{}", std::process::id()));
        let (dir, targets) = (root.join("run-7"), root.join("prometheus"));
        let mut server = serve_metrics(Registry::new(), 0, "test").unwrap();
        let addr = server.write_address(&dir, "learner-active", &targets).unwrap();
        assert_eq!(std::fs::read_to_string(&addr).unwrap(), server.local_addr().to_string());
        let file = targets.join("run-7.learner-active.json");
        let entry: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        assert_eq!(entry, serde_json::json!([{"targets": [server.local_addr().to_string()], "labels": {"process": "learner-active", "run": "run-7"}}]));
        assert_eq!(std::fs::read_dir(&targets).unwrap().count(), 1, "no temporary file is left");
        server.shutdown();
        assert!(!file.exists(), "the target goes with the endpoint");
        let mut quiet = serve_metrics(Registry::new(), 0, "test").unwrap();
        quiet.write_address(&dir, "actor-a0", std::path::Path::new("")).unwrap();
        assert_eq!(std::fs::read_dir(&targets).unwrap().count(), 0, "an empty targets folder writes none");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn an_unknown_path_gets_404() {
        let server = serve_metrics(Registry::new(), 0, "test").unwrap();
        let response = get(server.local_addr(), "/metric");
        assert!(response.starts_with("HTTP/1.1 404 Not Found\r\n"), "{response}");
    }

    #[test]
    fn a_garbage_request_does_not_stop_the_server_answering_the_next_one() {
        let server = serve_metrics(registry_with_counter(7), 0, "test").unwrap();
        let addr = server.local_addr();
        let response = exchange(addr, b"\x00\xffnot http at all\r\n\r\n");
        assert!(response.starts_with("HTTP/1.1 400 Bad Request\r\n"), "{response}");
        // A head longer than the cap, and a peer that hangs up before finishing its head.
        exchange(addr, &[b'a'; MAX_HEAD_BYTES + 10]);
        let mut half = TcpStream::connect(addr).unwrap();
        half.write_all(b"GET /metr").unwrap();
        half.shutdown(Shutdown::Both).unwrap();

        let response = get(addr, "/metrics");
        assert!(response.contains("\nproto_test_scraped_requests_total 7\n"), "{response}");
    }

    #[test]
    fn port_zero_binds_a_free_nonzero_port() {
        let server = serve_metrics(Registry::new(), 0, "test").unwrap();
        assert_ne!(server.local_addr().port(), 0);
        assert!(server.local_addr().ip().is_loopback());
    }

    #[test]
    fn a_taken_port_is_an_error_naming_it_and_suggesting_port_zero() {
        let first = serve_metrics(Registry::new(), 0, "test").unwrap();
        let port = first.local_addr().port();
        let error = serve_metrics(Registry::new(), port, "test").err().unwrap();
        let message = error.to_string();
        assert!(message.contains(&format!("127.0.0.1:{port}")), "{message}");
        assert!(message.contains("or 0 "), "{message}");
    }

    #[test]
    fn shutdown_stops_serving_and_frees_the_port() {
        let server = serve_metrics(Registry::new(), 0, "test").unwrap();
        let addr = server.local_addr();
        server.shutdown();
        assert!(TcpStream::connect(addr).is_err());
        serve_metrics(Registry::new(), addr.port(), "test").unwrap();
    }

    #[test]
    fn metric_names_follow_the_convention() {
        assert_eq!(metric_name("buffer-server", "inserted", "steps", true), "buffer_server_inserted_steps_total");
        assert_eq!(metric_name("learner", "train_step", "seconds", false), "learner_train_step_seconds");
        assert_eq!(metric_name("learner", "ood", "", false), "learner_ood");
    }

    #[test]
    fn init_tracing_can_be_called_twice() {
        init_tracing("info");
        init_tracing("debug");
        info!("tracing is set up");
    }
}
