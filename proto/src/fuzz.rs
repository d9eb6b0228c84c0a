//! Random and mutated buffers for every decoder in `proto`: each must answer `Ok` or `Err`, never
//! panic, and an `Ok` must be self-consistent. Used by the property test (CI) and by
//! `cargo run --release -p proto --example fuzz -- CASES` (the long run).
use crate::control::{self, ActionSpec, ActorRegistration, BatchMode, BatchRequest, LeaseAmount, LeaseMode, LeaseRequest, ObsSpec, Reply, Request};
use crate::wire::{self, ActionKind, ActionMeta, ActionView, FrameHeader, ObsKind, PayloadKind, StepMeta, StepView};

use crate::rng::SplitMix64 as Rng;

/// The decoders under test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoder {
    Frame,
    Step,
    Action,
    Batch,
    ControlRequest,
    ControlReply,
}

pub const DECODERS: [Decoder; 6] = [Decoder::Frame, Decoder::Step, Decoder::Action, Decoder::Batch, Decoder::ControlRequest, Decoder::ControlReply];

/// Outcome counts of a run.
#[derive(Debug, Default, Clone, Copy)]
pub struct Report {
    pub cases: u64,
    pub accepted: u64,
    pub rejected: u64,
}

fn seeds(decoder: Decoder, rng: &mut Rng) -> Vec<Vec<u8>> {
    match decoder {
        Decoder::Frame => {
            let mut h = FrameHeader::new(PayloadKind::Step, 4);
            h.stream_seq = rng.next_u64();
            let mut b = h.to_bytes().to_vec();
            b.extend_from_slice(&[1, 2, 3, 4]);
            vec![b]
        }
        Decoder::Step => {
            let meta = StepMeta {
                lease_id: 3,
                episode: 1,
                step_in_episode: 9,
                slot: 1,
                reward: 0.5,
                discount: 1.0,
                flags: wire::step_flags::IS_FIRST,
                obs_kind: ObsKind::F32Vector,
                action_kind: ActionKind::Continuous,
                obs_len: 12,
                action_len: 2,
            };
            let mut b = vec![0u8; meta.payload_len()];
            wire::encode_step(&meta, &[7u8; 12], &[0.1, 0.2], &mut b).expect("seed encodes");
            let img = StepMeta { obs_kind: ObsKind::U8Image, action_kind: ActionKind::Discrete, obs_len: 27, action_len: 1, ..meta };
            let mut c = vec![0u8; img.payload_len()];
            wire::encode_step(&img, &[9u8; 27], &[3.0], &mut c).expect("seed encodes");
            vec![b, c]
        }
        Decoder::Action => {
            let meta = ActionMeta { lease_id: 1, responds_to_seq: 2, slot: 0, action_kind: ActionKind::Continuous, action_len: 3, hold: false };
            let mut b = vec![0u8; 64];
            let n = wire::encode_action(&meta, &[1.0, 2.0, 3.0], &mut b).expect("seed encodes");
            b.truncate(n);
            vec![b]
        }
        Decoder::Batch => {
            let meta = wire::BatchMeta {
                batch_size: 2,
                length: 3,
                obs_kind: ObsKind::F32Vector,
                action_kind: ActionKind::Discrete,
                obs_bytes: 8,
                action_len: 1,
                index: 1,
                running_hash: 2,
            };
            let layout = wire::BatchLayout::of(&meta).expect("small layout");
            let mut b = vec![0u8; layout.total];
            wire::encode_batch_meta(&meta, &mut b).expect("seed encodes");
            vec![b]
        }
        Decoder::ControlRequest => vec![
            control::encode(
                1,
                &Request::Lease(LeaseRequest {
                    learner: "l".into(),
                    slots: 4,
                    mode: LeaseMode::Train { dataset: "d".into() },
                    amount: LeaseAmount::Episodes(4),
                    seed: 1,
                    regime: Some(crate::regime::Regime::Active),
                    start: None,
                    instance: 1,
                    run_dir: "/runs/a".into(),
                }),
            ),
            control::encode(
                2,
                &Request::RegisterActor(ActorRegistration {
                    actor: "a".into(),
                    slots: 2,
                    env: "toy/corridor".into(),
                    obs: ObsSpec::Image { height: 64, width: 64, channels: 3 },
                    action: ActionSpec::Continuous { dim: 6, low: -1.0, high: 1.0 },
                    dataset: "d".into(),
                    render: "paper".into(),
                    leasable: true,
                    run_dir: "/runs/a".into(),
                }),
            ),
            control::encode(
                3,
                &Request::Batch(BatchRequest {
                    learner: "l".into(),
                    dataset: "d".into(),
                    view: crate::regime::View::Full,
                    mode: BatchMode::Replay { recording: "r".into(), index: 5 },
                    batch_size: 16,
                    batch_length: 64,
                    timeout_ms: 10,
                }),
            ),
            control::encode(4, &Request::UnregisterActor { actor: "a".into(), published: vec![1, 2, 3] }),
        ],
        Decoder::ControlReply => vec![
            control::encode(1, &Reply::Unregistered { actor: "a".into(), acknowledged: vec![4, 5] }),
            control::encode(2, &Reply::Error(control::ErrorReply { code: control::ErrorCode::UnknownView, message: "x".into() })),
        ],
    }
}

fn mutate(rng: &mut Rng, base: &[u8]) -> Vec<u8> {
    let mut b = base.to_vec();
    let rounds = 1 + rng.below(4);
    for _ in 0..rounds {
        match rng.below(7) {
            0 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
            1 if !b.is_empty() => {
                let i = rng.below(b.len());
                b[i] = rng.next_u64() as u8;
            }
            2 => {
                let n = rng.below(b.len() + 1);
                b.truncate(n);
            }
            3 => {
                let extra = rng.below(16);
                for _ in 0..extra {
                    b.push(rng.next_u64() as u8);
                }
            }
            4 if b.len() >= 4 => {
                // Overwrite a 4-byte field with an extreme value: lengths are where decoders break.
                let i = rng.below(b.len() - 3);
                let v = [0u32, 1, u32::MAX, u32::MAX / 2, 0x8000_0000, 4096][rng.below(6)];
                b[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
            5 if b.len() >= 2 => {
                let i = rng.below(b.len());
                let j = rng.below(b.len());
                b.swap(i, j);
            }
            _ => {
                let i = rng.below(b.len() + 1);
                b.insert(i, rng.next_u64() as u8);
            }
        }
    }
    b
}

fn random(rng: &mut Rng) -> Vec<u8> {
    let len = [0, 1, 7, 40, 48, 100, 300][rng.below(7)] + rng.below(8);
    (0..len).map(|_| rng.next_u64() as u8).collect()
}

/// Feeds one buffer to a decoder; panics only if an accepted result is inconsistent.
pub fn check(decoder: Decoder, bytes: &[u8]) -> bool {
    match decoder {
        Decoder::Frame => match wire::decode_frame(bytes) {
            Ok((h, _, payload)) => {
                assert_eq!(payload.len(), h.payload_len as usize);
                true
            }
            Err(_) => false,
        },
        Decoder::Step => match StepView::decode(bytes) {
            Ok(v) => {
                assert_eq!(v.obs.len(), v.meta.obs_len as usize);
                assert_eq!(v.action().count(), v.meta.action_len as usize);
                assert!(v.meta.payload_len() <= bytes.len());
                true
            }
            Err(_) => false,
        },
        Decoder::Action => match ActionView::decode(bytes) {
            Ok(v) => {
                assert_eq!(v.values().count(), v.meta.action_len as usize);
                true
            }
            Err(_) => false,
        },
        Decoder::Batch => match wire::BatchView::decode(bytes) {
            Ok(v) => {
                assert!(v.layout.total <= bytes.len() && v.layout.is_terminal.end <= v.layout.total);
                true
            }
            Err(_) => false,
        },
        Decoder::ControlRequest => control::decode::<Request>(bytes).is_ok(),
        Decoder::ControlReply => control::decode::<Reply>(bytes).is_ok(),
    }
}

/// Runs `cases` buffers through `decoder`: half mutations of valid messages, half random bytes.
pub fn run(decoder: Decoder, cases: u64, seed: u64) -> Report {
    let mut rng = Rng::new(seed ^ (decoder as u64).wrapping_mul(0x1234_5678_9abc_def1));
    let seeds = seeds(decoder, &mut rng);
    for s in &seeds {
        assert!(check(decoder, s), "{decoder:?}: a valid seed message was rejected");
    }
    let mut report = Report::default();
    for i in 0..cases {
        let bytes = if i % 2 == 0 {
            let pick = rng.below(seeds.len());
            mutate(&mut rng, &seeds[pick])
        } else {
            random(&mut rng)
        };
        if check(decoder, &bytes) {
            report.accepted += 1;
        } else {
            report.rejected += 1;
        }
        report.cases += 1;
    }
    report
}
