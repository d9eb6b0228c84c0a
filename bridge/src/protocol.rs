//! What the two halves of a bridge say to each other over Zenoh: the key expressions, the hello,
//! the beats and the frame envelope.
//!
//! Every key lies under `tandem/<namespace>/bridge/<host>/`, where `<host>` names the remote half
//! (its `--host`):
//!
//! | key      | from → to | what                                                              |
//! |----------|-----------|-------------------------------------------------------------------|
//! | `hello`  | B → A     | query: [`Hello`], answered by a [`Welcome`] or a refusal          |
//! | `control`| B → A     | query: an actor's control request (proto's msgpack, as sent)      |
//! | `up`     | B → A     | actors' step frames, a [`Batch`] of [`FrameEnvelope`]s            |
//! | `down`   | A → B     | learners' action frames for the actors, a [`Batch`] of envelopes  |
//! | `beat-b` | B → A     | [`Beat`] every [`BEAT_EVERY`]: B is there, and its link epoch     |
//! | `beat-a` | A → B     | [`Beat`]: A is there, and the epoch it accepts from B (0: none)   |
//!
//! A frame crosses as proto's 40-byte [`FrameHeader`] and its payload, unchanged (encoded once, by
//! the actor or the learner), behind an envelope that names the actor (and, for actions, the
//! learner) and numbers the frames of one direction of one link epoch. A number that skips is a
//! lost frame (Zenoh drops what is in flight when a link breaks): the link is then re-made, and the
//! actors recover as from a restarted buffer-server (see the crate docs).
use std::time::Duration;

use proto::names::Namespace;
use proto::wire::{FrameHeader, FRAME_HEADER_BYTES};
use serde::{Deserialize, Serialize};

/// Version of this protocol; a peer of another version is refused at its hello.
pub const BRIDGE_VERSION: u16 = 1;
/// How often each half says it is there.
pub const BEAT_EVERY: Duration = Duration::from_millis(250);
/// Default time without a beat after which a half takes the link for lost.
pub const DEFAULT_LINK_TIMEOUT: Duration = Duration::from_secs(3);
/// First bytes of a [`FrameEnvelope`].
const MAGIC: u32 = u32::from_le_bytes(*b"TDMB");

/// The keys of one remote host's link.
#[derive(Debug, Clone)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    pub fn new(namespace: &Namespace, host: &str) -> Self {
        Self { prefix: format!("tandem/{}/bridge/{host}", namespace.as_str()) }
    }

    /// The same key of every host (`*` in the host's place), for the home half.
    pub fn any_host(namespace: &Namespace) -> Self {
        Self::new(namespace, "*")
    }

    /// The same key of every namespace and host, for the home half's hellos.
    pub fn any_namespace() -> Self {
        Self { prefix: "tandem/*/bridge/*".into() }
    }

    pub fn key(&self, what: &str) -> String {
        format!("{}/{what}", self.prefix)
    }

    /// The host named by a key under some host's prefix (`tandem/<ns>/bridge/<host>/<what>`).
    pub fn host_of(key: &str) -> Option<&str> {
        key.split('/').nth(3)
    }
}

/// The remote half introduces itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub bridge_version: u16,
    /// proto's frame layout and control versions of the remote half.
    pub layout_version: u16,
    pub control_version: u16,
    pub namespace: String,
    pub host: String,
    /// Random per link: frames and beats of an earlier link are told apart by it.
    pub epoch: u64,
}

impl Hello {
    pub fn new(namespace: &Namespace, host: &str, epoch: u64) -> Self {
        Self {
            bridge_version: BRIDGE_VERSION,
            layout_version: proto::wire::LAYOUT_VERSION,
            control_version: proto::control::CONTROL_VERSION,
            namespace: namespace.to_string(),
            host: host.to_owned(),
            epoch,
        }
    }

    /// Why the home half of `namespace` refuses this hello, if it does.
    pub fn refusal(&self, namespace: &Namespace, host_in_key: &str) -> Option<String> {
        let ours = Hello::new(namespace, host_in_key, self.epoch);
        if self.bridge_version != ours.bridge_version || self.layout_version != ours.layout_version || self.control_version != ours.control_version {
            return Some(format!(
                "versions differ: the remote half speaks bridge {} / frame layout {} / control {}, this one {} / {} / {}: run the same tandem build on both hosts",
                self.bridge_version, self.layout_version, self.control_version, ours.bridge_version, ours.layout_version, ours.control_version
            ));
        }
        if self.namespace != ours.namespace {
            return Some(format!(
                "the remote half serves namespace {:?}, this bridge {:?}: give both the same experiment config",
                self.namespace, ours.namespace
            ));
        }
        if self.host != host_in_key || !proto::names::valid_name(&self.host) {
            return Some(format!("host name {:?} does not match its key's {host_in_key:?} (or breaks the name rule)", self.host));
        }
        None
    }
}

/// The home half's answer to a [`Hello`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Welcome {
    Accepted { epoch: u64 },
    Refused(String),
}

/// A half is there. `epoch`: for B, its link epoch; for A, the epoch it accepts from this host
/// (0 when it knows none: B must say hello again).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Beat {
    pub epoch: u64,
}

/// Beats from a thread of their own, every [`BEAT_EVERY`] to each (key, epoch) it is given: a
/// half whose loop waits on a slow peer (a send held back, a buffer-server that takes its time)
/// still says it is there, so only a dead process or link goes silent.
pub struct Beater {
    links: std::sync::Arc<std::sync::Mutex<Vec<(String, u64)>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Beater {
    pub fn start(session: zenoh::Session) -> Self {
        let links = std::sync::Arc::new(std::sync::Mutex::new(Vec::<(String, u64)>::new()));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let thread = {
            let (links, stop) = (links.clone(), stop.clone());
            std::thread::Builder::new()
                .name("beats".into())
                .spawn(move || {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        let now: Vec<(String, u64)> = links.lock().map(|l| l.clone()).unwrap_or_default();
                        for (key, epoch) in now {
                            if let Err(e) = beat(&session, key, &Beat { epoch }) {
                                tracing::debug!(error = %e, "could not send a beat");
                            }
                        }
                        std::thread::sleep(BEAT_EVERY);
                    }
                })
                .expect("a thread starts")
        };
        Self { links, stop, thread: Some(thread) }
    }

    /// Beats go to these (key, epoch) from now on.
    pub fn set(&self, links: Vec<(String, u64)>) {
        if let Ok(mut l) = self.links.lock() {
            *l = links;
        }
    }
}

impl Drop for Beater {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(value).expect("bridge messages serialise")
}

pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8], what: &str) -> Result<T, String> {
    rmp_serde::from_slice(bytes).map_err(|e| format!("malformed {what}: {e}"))
}

/// Most bytes of frames sent in one Zenoh message: a message that fits in what is left of Zenoh's
/// 64 KiB batch (its TCP limit) after its own headers is sent whole, never split in fragments;
/// and the fuller the message, the fewer writes and reads per byte (12 KiB steps go five at a
/// time, not four as under a 48 KiB bound).
pub const BATCH_BYTES: usize = 65_535 - 512;

/// Frames sent together: each a 4-byte length and its envelope. Many small steps then cost Zenoh
/// one message, not one each.
#[derive(Default)]
pub struct Batch {
    buf: Vec<u8>,
}

impl Batch {
    /// Adds a frame. When the frame would take the batch past [`BATCH_BYTES`], the batch so far
    /// is returned first, to be sent (a frame larger than that alone goes in a batch of its own).
    #[must_use = "a returned batch must be sent"]
    pub fn push(&mut self, frame: &FrameEnvelope<'_>) -> Option<Vec<u8>> {
        let len = 4 + frame.encoded_len();
        let full = (!self.buf.is_empty() && self.buf.len() + len > BATCH_BYTES).then(|| self.take());
        if self.buf.is_empty() {
            self.buf.reserve(BATCH_BYTES.max(len));
        }
        self.buf.extend_from_slice(&((len - 4) as u32).to_le_bytes());
        frame.encode_into(&mut self.buf);
        full
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// The batch's bytes, handed over without a copy; the batch is empty after.
    pub fn take(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.buf)
    }
}

/// The frames of a batch, in order; a malformed one ends it (the error says why).
pub fn frames(bytes: &[u8]) -> impl Iterator<Item = Result<FrameEnvelope<'_>, String>> {
    let mut at = 0;
    std::iter::from_fn(move || {
        if at >= bytes.len() {
            return None;
        }
        let Some(len) = bytes.get(at..at + 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize) else {
            at = bytes.len();
            return Some(Err("truncated bridge batch".to_owned()));
        };
        let Some(frame) = bytes.get(at + 4..at + 4 + len) else {
            at = bytes.len();
            return Some(Err(format!("a bridge batch declares a {len}-byte frame past its end")));
        };
        at += 4 + len;
        let decoded = FrameEnvelope::decode(frame);
        if decoded.is_err() {
            at = bytes.len();
        }
        Some(decoded)
    })
}

/// Sends a beat ahead of the frames (a priority of its own, so a full data queue does not hold it
/// back) and drops it rather than wait when the link is congested: the next one follows.
pub fn beat(session: &zenoh::Session, key: String, beat: &Beat) -> zenoh::Result<()> {
    use zenoh::Wait;
    session.put(key, encode(beat)).priority(zenoh::qos::Priority::InteractiveHigh).congestion_control(zenoh::qos::CongestionControl::Drop).wait()
}

/// One frame across the link: whose it is, its place in the link's order, and the frame itself.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEnvelope<'a> {
    pub epoch: u64,
    /// Position among the frames of this direction and epoch, from 0.
    pub n: u64,
    pub actor: &'a str,
    /// The learner whose action this is (empty for steps).
    pub learner: &'a str,
    pub header: FrameHeader,
    pub payload: &'a [u8],
}

/// Fixed part of an envelope: magic, version, two reserved bytes, epoch, n.
const FIXED: usize = 4 + 2 + 2 + 8 + 8;

impl<'a> FrameEnvelope<'a> {
    /// Encoded size.
    pub fn encoded_len(&self) -> usize {
        FIXED + 2 + self.actor.len() + self.learner.len() + FRAME_HEADER_BYTES + self.payload.len()
    }

    /// Appends the encoding to `out` (the one copy of the payload on this side).
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        out.reserve(self.encoded_len());
        out.extend_from_slice(&MAGIC.to_le_bytes());
        out.extend_from_slice(&BRIDGE_VERSION.to_le_bytes());
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(&self.epoch.to_le_bytes());
        out.extend_from_slice(&self.n.to_le_bytes());
        for name in [self.actor, self.learner] {
            out.push(name.len() as u8);
            out.extend_from_slice(name.as_bytes());
        }
        out.extend_from_slice(&self.header.to_bytes());
        out.extend_from_slice(self.payload);
    }

    /// Reads an envelope; the error says what is wrong with it.
    pub fn decode(bytes: &'a [u8]) -> Result<Self, String> {
        let short = || format!("truncated bridge frame ({} bytes)", bytes.len());
        if bytes.len() < FIXED + 2 {
            return Err(short());
        }
        let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
        if u32::from_le_bytes(bytes[0..4].try_into().expect("4 bytes")) != MAGIC {
            return Err("not a bridge frame (bad magic)".into());
        }
        let version = u16::from_le_bytes([bytes[4], bytes[5]]);
        if version != BRIDGE_VERSION {
            return Err(format!("bridge frame of version {version}, this bridge speaks {BRIDGE_VERSION}"));
        }
        let (epoch, n) = (u64_at(8), u64_at(16));
        let mut at = FIXED;
        let name = |at: &mut usize| -> Result<&'a str, String> {
            let len = *bytes.get(*at).ok_or_else(short)? as usize;
            let raw = bytes.get(*at + 1..*at + 1 + len).ok_or_else(short)?;
            *at += 1 + len;
            std::str::from_utf8(raw).map_err(|_| "a name in a bridge frame is not UTF-8".to_owned())
        };
        let actor = name(&mut at)?;
        let learner = name(&mut at)?;
        let header_bytes = bytes.get(at..at + FRAME_HEADER_BYTES).ok_or_else(short)?;
        let header = FrameHeader::from_bytes(header_bytes).map_err(|e| format!("bad frame header: {e}"))?;
        let payload = &bytes[at + FRAME_HEADER_BYTES..];
        header.validate(payload.len()).map_err(|e| format!("bad frame header: {e}"))?;
        let payload = &payload[..header.payload_len as usize];
        Ok(Self { epoch, n, actor, learner, header, payload })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::PayloadKind;

    fn envelope<'a>(payload: &'a [u8], actor: &'a str) -> FrameEnvelope<'a> {
        let mut header = FrameHeader::new(PayloadKind::Step, payload.len() as u32);
        header.seq = 41;
        header.stream_seq = 7;
        FrameEnvelope { epoch: 9, n: 3, actor, learner: "", header, payload }
    }

    #[test]
    fn an_envelope_reads_back_as_written_and_every_truncation_is_refused() {
        let payload: Vec<u8> = (0..=255).collect();
        let e = envelope(&payload, "a0");
        let mut bytes = Vec::new();
        e.encode_into(&mut bytes);
        assert_eq!(bytes.len(), e.encoded_len());
        assert_eq!(FrameEnvelope::decode(&bytes).unwrap(), e);
        for cut in 0..bytes.len() {
            assert!(FrameEnvelope::decode(&bytes[..cut]).is_err(), "a frame cut at {cut} bytes was read");
        }
        let mut bad = bytes.clone();
        bad[0] ^= 1;
        assert!(FrameEnvelope::decode(&bad).unwrap_err().contains("magic"));
        let mut other = bytes.clone();
        other[4] = 99;
        assert!(FrameEnvelope::decode(&other).unwrap_err().contains("version 99"));
    }

    #[test]
    fn a_batch_reads_back_frame_by_frame_and_a_cut_one_ends_with_an_error() {
        let payloads: Vec<Vec<u8>> = (0..5).map(|i| vec![i as u8; 10 + i]).collect();
        let mut batch = Batch::default();
        for (i, p) in payloads.iter().enumerate() {
            assert!(batch.push(&FrameEnvelope { n: i as u64, ..envelope(p, "a0") }).is_none(), "five small frames fill no batch");
        }
        let bytes = batch.take();
        assert!(batch.is_empty());
        let read: Vec<FrameEnvelope> = frames(&bytes).map(Result::unwrap).collect();
        assert_eq!(
            read.iter().map(|f| (f.n, f.payload.to_vec())).collect::<Vec<_>>(),
            payloads.iter().cloned().enumerate().map(|(i, p)| (i as u64, p)).collect::<Vec<_>>()
        );
        let cut = &bytes[..bytes.len() - 3];
        let results: Vec<_> = frames(cut).collect();
        assert_eq!(results.len(), 5);
        assert!(results[..4].iter().all(Result::is_ok) && results[4].is_err());
    }

    #[test]
    fn a_batch_goes_before_a_frame_would_take_it_past_the_bound_and_a_large_frame_goes_alone() {
        let step = vec![1u8; 12_348];
        let mut batch = Batch::default();
        let mut sent = Vec::new();
        for i in 0..11 {
            sent.extend(batch.push(&FrameEnvelope { n: i, ..envelope(&step, "a0") }));
        }
        sent.push(batch.take());
        assert_eq!(sent.iter().map(|b| frames(b).count()).collect::<Vec<_>>(), [5, 5, 1]);
        assert!(sent.iter().all(|b| b.len() <= BATCH_BYTES));
        let large = vec![2u8; BATCH_BYTES];
        let first = batch.push(&FrameEnvelope { n: 11, ..envelope(&step, "a0") });
        assert!(first.is_none());
        let before = batch.push(&FrameEnvelope { n: 12, ..envelope(&large, "a0") }).expect("the step goes first");
        assert_eq!(frames(&before).count(), 1);
        let alone = batch.take();
        assert_eq!(frames(&alone).map(|f| f.unwrap().n).collect::<Vec<_>>(), [12]);
    }

    #[test]
    fn hellos_of_another_version_namespace_or_host_are_refused_with_the_reason() {
        let ns = Namespace::new("exp").unwrap();
        let good = Hello::new(&ns, "hostb", 5);
        assert_eq!(good.refusal(&ns, "hostb"), None);
        let old = Hello { bridge_version: 0, ..good.clone() };
        assert!(old.refusal(&ns, "hostb").unwrap().contains("versions differ"));
        let other = Hello::new(&Namespace::new("other").unwrap(), "hostb", 5);
        assert!(other.refusal(&ns, "hostb").unwrap().contains("namespace \"other\""));
        assert!(good.refusal(&ns, "hostc").unwrap().contains("does not match"));
    }

    #[test]
    fn the_host_is_read_from_a_key() {
        let keys = Keys::new(&Namespace::new("exp").unwrap(), "hostb");
        assert_eq!(Keys::host_of(&keys.key("up")), Some("hostb"));
        assert_eq!(keys.key("up"), "tandem/exp/bridge/hostb/up");
    }
}
