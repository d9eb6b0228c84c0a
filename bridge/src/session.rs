//! The Zenoh session of each half: where it listens or connects (never a wildcard address unless
//! asked), no scouting and no connection made by gossip (a bridge finds its peer by its address),
//! and the shared key, Zenoh's user–password authentication: a peer without the key cannot open a
//! session.
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use zenoh::Wait;

/// The user name the shared key goes with (Zenoh's `usrpwd` authentication).
const KEY_USER: &str = "tandem-bridge";

/// Why a session could not be made. Each names the thing and what to do.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("endpoint {0:?} is not tcp/<address>:<port> (e.g. tcp/10.0.0.1:7447)")]
    Endpoint(String),
    #[error(
        "endpoint {0:?} listens on every address: name the address of the interface the remote host reaches (e.g. tcp/10.0.0.1:7447), or pass --allow-any-address"
    )]
    Wildcard(String),
    #[error("cannot read the key file {path}: {detail} (a file with one line, the shared key, the same on both hosts)")]
    Key { path: PathBuf, detail: String },
    #[error("the key file {0} holds no key (one line of at least 16 characters, no ':')")]
    WeakKey(PathBuf),
    #[error("cannot set Zenoh's {key} to {value}: {detail}")]
    Config { key: &'static str, value: String, detail: String },
    #[error("cannot open a Zenoh session ({what} {endpoint}): {detail}. {hint}")]
    Open { what: &'static str, endpoint: String, detail: String, hint: &'static str },
}

/// A `tcp/<ip>:<port>` endpoint.
fn parse_endpoint(endpoint: &str) -> Result<std::net::SocketAddr, SessionError> {
    let addr = endpoint.strip_prefix("tcp/").ok_or_else(|| SessionError::Endpoint(endpoint.to_owned()))?;
    addr.parse().map_err(|_| SessionError::Endpoint(endpoint.to_owned()))
}

/// Checks a listen endpoint: a concrete address, unless `allow_any`.
pub fn check_listen(endpoint: &str, allow_any: bool) -> Result<(), SessionError> {
    let addr = parse_endpoint(endpoint)?;
    let any = match addr.ip() {
        IpAddr::V4(ip) => ip.is_unspecified(),
        IpAddr::V6(ip) => ip.is_unspecified(),
    };
    if any && !allow_any {
        return Err(SessionError::Wildcard(endpoint.to_owned()));
    }
    Ok(())
}

/// Reads the shared key: the file's first line.
pub fn read_key(path: &Path) -> Result<String, SessionError> {
    let text = std::fs::read_to_string(path).map_err(|e| SessionError::Key { path: path.to_owned(), detail: e.to_string() })?;
    let key = text.lines().next().unwrap_or("").trim().to_owned();
    if key.len() < 16 || key.contains(':') {
        return Err(SessionError::WeakKey(path.to_owned()));
    }
    Ok(key)
}

fn set(config: &mut zenoh::Config, key: &'static str, value: String) -> Result<(), SessionError> {
    config.insert_json5(key, &value).map_err(|e| SessionError::Config { key, value, detail: e.to_string() })
}

fn quoted(s: &str) -> String {
    serde_json::to_string(s).expect("a string serialises")
}

/// What Zenoh may hold of one link's received batches (16 of 64 KiB).
const RX_BUFFER_BYTES: usize = 16 * 65_535;

/// Settings both halves share: no multicast scouting, no connection made by gossip; Zenoh's own link lease, and the
/// longest a blocked send may wait before Zenoh closes the link, are the bridge's link timeout
/// (so a dead link never holds a send longer than the bridge would wait for a beat).
fn base(mode: &str, link_timeout: Duration) -> Result<zenoh::Config, SessionError> {
    let mut config = zenoh::Config::default();
    set(&mut config, "mode", quoted(mode))?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    // Gossip stays on (a peer without it warns that it cannot de-duplicate routed data), but
    // never makes a connection by itself: a bridge talks only to the peer it was given.
    set(&mut config, "scouting/gossip/autoconnect", "{ router: [], peer: [], client: [] }".into())?;
    let ms = link_timeout.as_millis().max(1000);
    set(&mut config, "transport/link/tx/lease", ms.to_string())?;
    set(&mut config, "transport/link/tx/queue/congestion_control/block/wait_before_close", (ms * 1000).to_string())?;
    // Zenoh reads a link into a pool of `buffer_size / 64 KiB` buffers, and a received message
    // holds its buffer until the reader drops it. With the default (one buffer), a read while
    // that buffer is still held allocates and zeroes a fresh 64 KiB; 16 are recycled instead.
    set(&mut config, "transport/link/rx/buffer_size", RX_BUFFER_BYTES.to_string())?;
    Ok(config)
}

/// The home half: a peer listening on `endpoint` only. With `key`, a remote half must present it.
/// The dictionary Zenoh reads the key from is written to `key_dir` (readable by this user only).
pub fn open_home(endpoint: &str, allow_any: bool, key: Option<&str>, key_dir: &Path, link_timeout: Duration) -> Result<zenoh::Session, SessionError> {
    check_listen(endpoint, allow_any)?;
    let mut config = base("peer", link_timeout)?;
    set(&mut config, "listen/endpoints", format!("[{}]", quoted(endpoint)))?;
    set(&mut config, "connect/endpoints", "[]".into())?;
    if let Some(key) = key {
        let file = key_dir.join("bridge-keys.txt");
        write_private(&file, &format!("{KEY_USER}:{key}\n")).map_err(|e| SessionError::Key { path: file.clone(), detail: e.to_string() })?;
        set(&mut config, "transport/auth/usrpwd/dictionary_file", quoted(&file.display().to_string()))?;
    }
    zenoh::open(config).wait().map_err(|e| SessionError::Open {
        what: "listening on",
        endpoint: endpoint.to_owned(),
        detail: e.to_string(),
        hint: "Is the address one of this host's, and the port free?",
    })
}

/// The remote half: a client of the home half at `endpoint`, presenting `key` if given.
/// One attempt: it fails at once when the home half cannot be reached (the caller tries again).
pub fn open_remote(endpoint: &str, key: Option<&str>, link_timeout: Duration) -> Result<zenoh::Session, SessionError> {
    parse_endpoint(endpoint)?;
    let mut config = base("client", link_timeout)?;
    set(&mut config, "connect/endpoints", format!("[{}]", quoted(endpoint)))?;
    set(&mut config, "listen/endpoints", "[]".into())?;
    if let Some(key) = key {
        set(&mut config, "transport/auth/usrpwd/user", quoted(KEY_USER))?;
        set(&mut config, "transport/auth/usrpwd/password", quoted(key))?;
    }
    zenoh::open(config).wait().map_err(|e| SessionError::Open {
        what: "connecting to",
        endpoint: endpoint.to_owned(),
        detail: e.to_string(),
        hint: "Is `bridge listen` running there, reachable from here, and do both sides use the same --key-file?",
    })
}

fn write_private(path: &Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new().write(true).create(true).truncate(true).mode(0o600).open(path)?;
    f.write_all(text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wildcard_listen_addresses_are_refused_unless_allowed_and_bad_endpoints_named() {
        assert!(check_listen("tcp/10.0.0.1:7447", false).is_ok());
        for any in ["tcp/0.0.0.0:7447", "tcp/[::]:7447"] {
            assert!(matches!(check_listen(any, false), Err(SessionError::Wildcard(_))), "{any}");
            assert!(check_listen(any, true).is_ok());
        }
        for bad in ["10.0.0.1:7447", "udp/10.0.0.1:7447", "tcp/host:7447", "tcp/10.0.0.1"] {
            let e = check_listen(bad, false).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("tcp/<address>:<port>"), "{e}");
        }
    }

    #[test]
    fn a_short_key_or_one_with_a_colon_is_refused() {
        let dir = std::env::temp_dir().join(format!("bridge-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("key");
        for (text, ok) in [("short\n", false), ("has:a:colon-and-long-enough\n", false), ("0123456789abcdef0123\n", true)] {
            std::fs::write(&file, text).unwrap();
            assert_eq!(read_key(&file).is_ok(), ok, "{text:?}");
        }
        assert!(matches!(read_key(&dir.join("missing")), Err(SessionError::Key { .. })));
        let _ = std::fs::remove_dir_all(dir);
    }
}
