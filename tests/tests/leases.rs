//! Leases through the real processes: a buffer-server, an `actor serve` and `learner act`
//! learners, over iceoryx2. Eval steps are never stored, train steps are, every one; a learner that
//! dies loses its lease and the slots return to the pool; two learners share one actor.
use std::process::Command;
use std::time::Duration;

use tests::{bin, last_json, Experiment, Proc};

trait Leasing {
    fn actor(&self, slots: u32) -> Proc;
    fn actor_of(&self, env: &str, slots: u32) -> Proc;
    fn act(&self, id: &str, extra: &[&str]) -> Proc;
}

fn experiment(test: &str) -> Experiment {
    Experiment::new(test).with_sets(&["buffer.lease_timeout_ms=3000", "actor.action_timeout_ms=1500"])
}

impl Leasing for Experiment {
    fn actor(&self, slots: u32) -> Proc {
        self.actor_of("toy/corridor", slots)
    }

    fn actor_of(&self, env: &str, slots: u32) -> Proc {
        Proc::spawn(
            "actor serve",
            Command::new(bin("actor")).args(["serve", "--id", "a0", "--dataset", "active"]).args(self.args(&[
                "--set",
                &format!("actor.slots={slots}"),
                "--set",
                &format!("actor.env=\"{env}\""),
            ])),
        )
    }

    fn act(&self, id: &str, extra: &[&str]) -> Proc {
        Proc::spawn("learner act", Command::new(bin("learner")).args(["act", "--id", id, "--timeout-s", "60"]).args(extra).args(self.args(&[])))
    }
}

#[test]
fn eval_leases_store_nothing_train_leases_store_every_step_and_a_dead_holder_frees_its_slots() {
    let exp = experiment("leases");
    let server = exp.server();
    let actor = exp.actor(2);

    // Eval: 2 slots × 3 episodes of the corridor under the random policy.
    let eval = last_json("learner act eval", &exp.act("l1", &["--slots", "2", "--episodes", "3", "--mode", "eval"]).finish(Duration::from_secs(90)));
    assert_eq!(eval["episodes"], 6, "{eval}");
    assert_eq!(eval["mode"], "eval");
    assert_eq!(eval["env"], "toy/corridor");
    let len = eval["length_mean"].as_f64().unwrap();
    assert!((1.0..=20.0).contains(&len), "corridor episodes last 7..=20 steps: {eval}");

    // Train: every step published under the lease is stored (first steps included).
    let train =
        last_json("learner act train", &exp.act("l2", &["--slots", "1", "--episodes", "4", "--mode", "train", "--seed", "3"]).finish(Duration::from_secs(90)));
    assert_eq!(train["episodes"], 4, "{train}");
    let train_steps = train["steps"].as_u64().unwrap();

    // A holder killed mid-lease: its heartbeats stop, the server ends the lease, and the actor's
    // slots serve the next learner.
    let doomed = exp.act("l3", &["--slots", "2", "--episodes", "1000000", "--mode", "eval"]);
    std::thread::sleep(Duration::from_millis(1500));
    drop(doomed);
    let after = last_json("learner act after", &exp.act("l4", &["--slots", "2", "--episodes", "1", "--mode", "eval"]).finish(Duration::from_secs(90)));
    assert_eq!(after["episodes"], 2, "{after}");

    actor.interrupt();
    let actor_out = actor.finish(Duration::from_secs(30));
    let actor_summary = last_json("actor serve", &actor_out);
    server.interrupt();
    server.finish(Duration::from_secs(30));

    assert_eq!(actor_summary["train_steps"], train_steps, "{actor_summary}");
    assert!(actor_summary["leases_revoked"].as_u64().unwrap() + actor_summary["leases_action_timeout"].as_u64().unwrap() >= 1, "{actor_summary}");
    assert_eq!(actor_summary["published"], actor_summary["acknowledged"], "{actor_summary}");
    let active = exp.stored("active");
    assert_eq!(active["steps"], train_steps, "only the train lease's steps are stored: {active}");
    assert_eq!(active["episodes"], 4, "{active}");
    assert_eq!(active["gaps"], 0);
    assert_eq!(active["duplicates"], 0);
}

/// A holder killed mid-lease and started again at once under its id (as a resumed learner is)
/// gets its next lease served: the server ends the predecessor's lease at the new process's first
/// word (not after a timeout: both are long here), and the actor reads the new process's actions,
/// not its dead predecessor's stream, and starts the slots only once that new process reads its
/// steps.
/// The buffer-server's metric line of eval slots leased now.
fn eval_slots_leased(exp: &Experiment) -> String {
    let Ok(addr) = std::fs::read_to_string(exp.run_dir.join("metrics-buffer-server.addr")) else { return String::new() };
    let metrics = tests::http_get(&addr, "/metrics");
    metrics.lines().find(|l| l.starts_with("buffer_server_leased") && l.contains("mode=\"eval\"")).unwrap_or("").to_owned()
}

#[test]
fn a_holder_restarted_under_its_id_is_served_by_a_fresh_handshake() {
    let exp = Experiment::new("leases3").with_sets(&["buffer.lease_timeout_ms=20000", "actor.action_timeout_ms=20000"]);
    let server = exp.server();
    let actor = exp.actor(2);
    for round in 0..3 {
        let doomed = exp.act("same", &["--slots", "2", "--episodes", "1000000", "--mode", "eval"]);
        // Killed once it holds its lease (the server's gauge of leased eval slots says 2).
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while !eval_slots_leased(&exp).contains("} 2") {
            assert!(std::time::Instant::now() < deadline, "round {round}: the holder got no lease: {}", eval_slots_leased(&exp));
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(300));
        drop(doomed);
        let again = last_json("learner act again", &exp.act("same", &["--slots", "2", "--episodes", "1", "--mode", "eval"]).finish(Duration::from_secs(90)));
        assert_eq!(again["episodes"], 2, "round {round}: {again}");
    }
    actor.interrupt();
    let out = actor.finish(Duration::from_secs(30));
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!log.contains("stream writer restarted"), "the actor read a restarted holder through its predecessor's stream:\n{log}");
    assert!(!log.contains("never connected"), "{log}");
    let summary = last_json("actor serve", &out);
    assert_eq!(summary["leases_done"], 3, "{summary}");
    assert_eq!((summary["leases_revoked"].as_u64(), summary["leases_action_timeout"].as_u64()), (Some(3), Some(0)), "{summary}");
    server.interrupt();
    let log = server.finish(Duration::from_secs(30));
    let log = String::from_utf8_lossy(&log.stderr);
    assert_eq!(log.matches("its predecessor's leases end").count(), 3, "{log}");
}

#[test]
fn two_learners_share_one_actor_and_a_request_larger_than_any_actor_is_refused() {
    let exp = experiment("leases2");
    let server = exp.server();
    let actor = exp.actor(2);
    let a = exp.act("la", &["--slots", "1", "--episodes", "5", "--mode", "eval", "--seed", "1"]);
    let b = exp.act("lb", &["--slots", "1", "--episodes", "5", "--mode", "eval", "--seed", "2"]);
    let (a, b) = (last_json("la", &a.finish(Duration::from_secs(90))), last_json("lb", &b.finish(Duration::from_secs(90))));
    assert_eq!((a["episodes"].as_u64(), b["episodes"].as_u64()), (Some(5), Some(5)), "{a} {b}");

    let out = exp.act("big", &["--slots", "3", "--episodes", "1"]).finish(Duration::from_secs(30));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("3 slots asked for") && err.contains("has 2"), "{err}");
    actor.interrupt();
    actor.finish(Duration::from_secs(30));
    server.interrupt();
    server.finish(Duration::from_secs(30));
}

#[test]
fn an_env_failure_ends_the_episode_with_a_flag_and_the_actor_keeps_serving() {
    let exp = experiment("fragile");
    let server = exp.server();
    let actor = exp.actor_of("toy/fragile", 1);
    // Random walks reach the fragile cell often: some of the 30 episodes end there.
    let out = last_json("learner act", &exp.act("lf", &["--slots", "1", "--episodes", "30", "--mode", "train", "--seed", "5"]).finish(Duration::from_secs(90)));
    assert_eq!(out["episodes"], 30, "{out}");
    let failures = out["env_failures"].as_u64().unwrap();
    assert!(failures > 0, "the learner saw the ENV_FAILURE flag: {out}");
    // The actor is still serving.
    let again = last_json("learner act again", &exp.act("lg", &["--slots", "1", "--episodes", "2", "--mode", "eval"]).finish(Duration::from_secs(90)));
    assert_eq!(again["episodes"], 2, "{again}");
    actor.interrupt();
    let summary = last_json("actor serve", &actor.finish(Duration::from_secs(30)));
    server.interrupt();
    server.finish(Duration::from_secs(30));
    assert!(summary["env_failures"].as_u64().unwrap() >= failures, "{summary}");
    let stored = exp.stored("active");
    assert_eq!(stored["episodes"], 30, "{stored}");
    assert!(stored["return_mean"].as_f64().is_some_and(f64::is_finite), "no NaN reached the store: {stored}");
}
