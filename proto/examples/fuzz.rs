//! Long fuzz run of every proto decoder: `cargo run --release -p proto --example fuzz -- [CASES] [SEED]`.
use proto::fuzz::{run, DECODERS};

fn main() {
    let mut args = std::env::args().skip(1);
    let cases: u64 = args.next().map(|a| a.parse().expect("CASES must be an integer")).unwrap_or(10_000_000);
    let seed: u64 = args.next().map(|a| a.parse().expect("SEED must be an integer")).unwrap_or(1);
    for decoder in DECODERS {
        let t = std::time::Instant::now();
        let r = run(decoder, cases, seed);
        println!(
            "{{\"decoder\":\"{decoder:?}\",\"cases\":{},\"accepted\":{},\"rejected\":{},\"seconds\":{:.2}}}",
            r.cases,
            r.accepted,
            r.rejected,
            t.elapsed().as_secs_f64()
        );
    }
}
