//! The DMC envs as tandem hosts them: episode shape, action scaling, and the error without
//! dm_control. (Their agreement with dm_control itself is `dmc_reference.rs`.)
use std::process::Command;

use actor::env::dmc::{DmcEnv, ACTION_REPEAT, EPISODE_CONTROL_STEPS};
use actor::env::{self, Env, Observation};
use proto::config::ObsMode;
use proto::control::ActionSpec;
use proto::rng::SplitMix64;

#[test]
fn a_dmc_episode_is_500_agent_steps_that_end_truncated_with_discount_one() {
    let mut env = env::make("dmc/cheetah_run", ObsMode::Proprio).unwrap();
    assert_eq!(env.action_spec(), ActionSpec::Continuous { dim: 6, low: -1.0, high: 1.0 });
    let first = env.reset(3);
    assert!(first.is_first && !first.is_last && first.reward == 0.0);
    let agent_steps = (EPISODE_CONTROL_STEPS / ACTION_REPEAT) as usize;
    for t in 1..=agent_steps {
        let step = env.step(&[0.5, -0.5, 0.2, 0.0, 1.0, -1.0]);
        assert_eq!(step.is_last, t == agent_steps, "agent step {t}");
        assert!(!step.is_terminal && step.discount == 1.0 && !step.is_first);
        assert!((0.0..=2.0).contains(&step.reward), "two control steps of rewards in [0, 1]: {}", step.reward);
    }
    let again = env.reset(3);
    assert_eq!(again.obs, first.obs, "the same seed gives the same start");
}

#[test]
fn agent_actions_in_the_unit_box_span_each_quadruped_actuator_s_control_range() {
    // quadruped's lift actuators have ctrlrange [-1, 1.1] and its extend actuators [-.8, .8]: the
    // agent's +1 must reach each upper end, as DreamerV3's NormalizeAction maps it.
    let mut agent = DmcEnv::new("quadruped_run").unwrap();
    let mut raw = DmcEnv::new("quadruped_run").unwrap();
    agent.reset(7);
    raw.reset(7);
    let upper: Vec<f64> = (0..12).map(|i| [1.0, 1.1, 0.8][i % 3]).collect();
    for _ in 0..5 {
        let step = agent.step(&[1.0; 12]);
        raw.step_f64(&upper);
        let Observation::Vector(obs) = step.obs else { panic!("proprio") };
        let expected: Vec<f32> = raw.observation_f64().iter().map(|&x| x as f32).collect();
        assert_eq!(obs, expected);
    }
}

#[test]
fn step_into_gives_the_bytes_of_step_s_observation_on_every_task() {
    let check = |id: &str, obs: ObsMode, steps: usize| {
        let mut by_value = env::make(id, obs).unwrap();
        let mut into = env::make(id, obs).unwrap();
        let ActionSpec::Continuous { dim, .. } = by_value.action_spec() else { panic!("continuous") };
        let (mut rng, mut scratch, mut expected) = (SplitMix64::new(11), Vec::new(), Vec::new());
        for t in 0..steps {
            let (step, (info, bytes)) = if t % 40 == 0 {
                let seed = rng.next_u64();
                (by_value.reset(seed), into.reset_into(seed, &mut scratch))
            } else {
                let action: Vec<f32> = (0..dim).map(|_| 2.0 * rng.unit_f32() - 1.0).collect();
                (by_value.step(&action), into.step_into(&action, &mut scratch))
            };
            step.obs.write_bytes(&mut expected);
            assert_eq!((info, bytes), (step.info(), &expected[..]), "{id} {obs:?} step {t}");
        }
    };
    for id in env::dmc::IDS {
        check(id, ObsMode::Proprio, 120);
    }
    check("dmc/cheetah_run", ObsMode::Vision, 45);
}

#[test]
fn without_dm_control_the_error_names_the_path_and_the_bootstrap() {
    let out = Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(["rollout", "--env", "dmc/cheetah_run", "--episodes", "1"])
        .env("TANDEM_DM_CONTROL", "/nonexistent/dm_control")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/dm_control/suite") && err.contains("deploy/bootstrap"), "{err}");
}

#[test]
fn a_rollout_of_zero_episodes_is_refused_naming_the_flag() {
    let out = Command::new(env!("CARGO_BIN_EXE_actor")).args(["rollout", "--env", "toy/corridor", "--episodes", "0"]).output().unwrap();
    assert!(!out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--episodes") && err.contains('0'), "{err}");
}

#[test]
fn the_physics_step_count_includes_each_episode_start_s_settling() {
    // dm_control's cheetah settles the model for 200 physics steps at every episode start; a
    // control step is 1 physics step (timestep 0.01 s), an agent step 2 of them (action repeat 2).
    // walker starts without settling; its control step is 10 physics steps (0.025 s / 0.0025 s).
    for (id, start, per_agent_step) in [("dmc/cheetah_run", 200, 2), ("dmc/walker_walk", 0, 20)] {
        let mut env = env::make(id, ObsMode::Proprio).unwrap();
        let dim = match env.action_spec() {
            ActionSpec::Continuous { dim, .. } => dim as usize,
            other => panic!("{other:?}"),
        };
        let before = env.physics_steps_taken().unwrap();
        env.reset(1);
        let reset = env.physics_steps_taken().unwrap() - before;
        assert_eq!(reset, start, "{id}: physics steps of a reset");
        for _ in 0..3 {
            env.step(&vec![0.1; dim]);
        }
        assert_eq!(env.physics_steps_taken().unwrap() - before, start + 3 * per_agent_step, "{id}");
        assert_eq!(env.physics_steps_per_env_step(), Some(per_agent_step as u32), "{id}");
    }
}
