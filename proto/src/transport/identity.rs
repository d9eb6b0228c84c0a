//! Who a process is: its per-process instance and random ids.

/// This process's instance: random, drawn once per process. A learner sends it with its lease
/// requests and heartbeats, so the buffer-server tells a learner restarted under its id from the
/// one before it (and ends the predecessor's leases at once).
pub fn process_instance() -> u64 {
    static INSTANCE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *INSTANCE.get_or_init(|| random_u64().max(1))
}

/// A random u64 from the OS, for writer epochs and file identities.
pub fn random_u64() -> u64 {
    let mut buf = [0u8; 8];
    if std::fs::File::open("/dev/urandom").and_then(|mut f| std::io::Read::read_exact(&mut f, &mut buf)).is_ok() {
        return u64::from_le_bytes(buf);
    }
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    t.as_nanos() as u64 ^ ((std::process::id() as u64) << 32)
}
