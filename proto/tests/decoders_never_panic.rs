//! Every decoder gets 1M random and mutated buffers (half each) and must reject or accept them
//! cleanly. The long run: `cargo run --release -p proto --example fuzz -- 100000000`.
use proto::fuzz::{run, DECODERS};

#[test]
fn every_decoder_survives_a_million_random_and_mutated_buffers() {
    let cases: u64 = std::env::var("TANDEM_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(1_000_000);
    for decoder in DECODERS {
        let report = run(decoder, cases, 0x7a9d);
        assert_eq!(report.cases, cases);
        // Mutations must exercise both paths, or the seeds are not reaching the decoder's checks.
        assert!(report.rejected > 0, "{decoder:?} rejected nothing: {report:?}");
        assert!(report.accepted > 0, "{decoder:?} accepted nothing: {report:?}");
    }
}
