//! What the bridge refuses, on this host's loopback (no second host needed): a wildcard listen
//! address unless asked for, a remote half without the shared key or with another one, and a
//! remote half of another experiment. Each refusal names the reason; the home half goes on
//! serving, and a proper remote half links after them.
use std::process::Command;
use std::time::Duration;

use tests::{bin, Experiment, Proc};

fn port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn key_file(exp: &Experiment, name: &str, key: &str) -> String {
    let path = std::env::temp_dir().join(format!("tandem-test-{}-{name}", exp.ns));
    std::fs::write(&path, format!("{key}\n")).unwrap();
    path.display().to_string()
}

fn bridge(args: &[&str], exp: &Experiment) -> Command {
    let mut c = Command::new(bin("bridge"));
    c.args(args).args(exp.args(&[]));
    c
}

#[test]
fn a_wildcard_listen_address_is_refused_unless_allowed() {
    let exp = Experiment::new("bridgewild");
    let out = bridge(&["listen", "--listen", &format!("tcp/0.0.0.0:{}", port())], &exp).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("listens on every address") && err.contains("--allow-any-address"), "{err}");
}

#[test]
fn a_remote_half_without_the_key_with_another_key_or_of_another_experiment_is_refused() {
    let exp = Experiment::new("bridgekey");
    let key = key_file(&exp, "key", "the-right-key-0123456789");
    let wrong = key_file(&exp, "wrong", "a-wrong-key-9876543210");
    let endpoint = format!("tcp/127.0.0.1:{}", port());
    let home = Proc::spawn("bridge listen", &mut bridge(&["listen", "--listen", &endpoint, "--key-file", &key], &exp));
    std::thread::sleep(Duration::from_millis(500));
    let connect = |extra: &[&str], exp: &Experiment| {
        let mut args = vec!["connect", "--connect", &endpoint, "--host", "hostb", "--give-up-after-s", "3"];
        args.extend_from_slice(extra);
        bridge(&args, exp).output().unwrap()
    };
    for (what, extra) in [("no key", vec![]), ("another key", vec!["--key-file", wrong.as_str()])] {
        let out = connect(&extra, &exp);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{what}: {err}");
        assert!(err.contains("no link to the home bridge") && err.contains("same --key-file"), "{what}: {err}");
    }
    let other = Experiment::new("bridgeother");
    let out = connect(&["--key-file", &key], &other);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "another experiment's remote half: {err}");
    assert!(err.contains("refused this host") && err.contains(&format!("namespace {:?}", other.ns)), "{err}");
    // The home half serves on: the right key and namespace link.
    let good = Proc::spawn("bridge connect", &mut bridge(&["connect", "--connect", &endpoint, "--host", "hostb", "--key-file", &key], &exp));
    std::thread::sleep(Duration::from_secs(2));
    good.interrupt();
    let good = good.finish(Duration::from_secs(20));
    assert!(String::from_utf8_lossy(&good.stderr).contains("linked"), "{}", String::from_utf8_lossy(&good.stderr));
    home.interrupt();
    let home = home.finish(Duration::from_secs(20));
    let log = String::from_utf8_lossy(&home.stderr);
    assert!(log.contains("refused a bridge peer") && log.contains("namespace"), "the home half logs the refusal: {log}");
    let summary = tests::last_json("bridge listen", &home);
    assert_eq!((summary["refused_hellos"].as_u64(), summary["links"].as_u64()), (Some(1), Some(1)), "{summary}");
    for f in [key, wrong] {
        let _ = std::fs::remove_file(f);
    }
}
