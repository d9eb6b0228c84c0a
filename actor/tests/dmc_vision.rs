//! `vision` observations of the DMC tasks against dm_control 1.0.50's own renderer.
//!
//! `tests/dmc_vision.py` steps each task in dm_control (seeded random actions), writes the physics
//! state and the frame DreamerV3 renders from it, `physics.render(64, 64, camera_id=…)`, plus the
//! frame of another camera. We put the same state into our env (`DmcEnv::set_start`) with the
//! `paper` preset and compare pixels. Both sides draw through MuJoCo 3.17 and the same Mesa
//! (llvmpipe through EGL), so the frames agree to within [`PAPER_MAX_ABS`] per channel on at most
//! [`PAPER_MAX_DIFFERING`] of the values. Measured here: identical, all 8 tasks (max |Δ| 0); the
//! slack is for a machine whose EGL device differs between the two processes. The same tolerance
//! must *reject* what a wrong setup gives: the other camera, the frame flipped upside down or
//! left to right, and the `fast` preset (measured: the closest of those, hopper's fast frame, has
//! 9.8% of its values off and max |Δ| 105).
use std::path::{Path, PathBuf};
use std::process::Command;

use actor::env::dmc::replay::StartState;
use actor::env::dmc::{self, camera_id, DmcEnv, RenderPreset, ACTION_REPEAT};
use actor::env::mujoco::render::IMAGE_SIZE;
use actor::env::{self, Env, Observation};
use proto::config::ObsMode;
use proto::control::ObsSpec;

/// Tasks compared with dm_control: every hosted task that dm_control ships (point_mass_maze is
/// ExORL's; its XML is ours, so a comparison would test nothing new).
const TASKS: &[&str] = &["cheetah_run", "walker_walk", "quadruped_run", "reacher_hard", "cup_catch", "finger_turn_hard", "hopper_hop", "humanoid_walk"];

/// Largest per-channel difference allowed between our `paper` frame and dm_control's.
const PAPER_MAX_ABS: u8 = 2;
/// Largest fraction of channel values allowed to differ at all.
const PAPER_MAX_DIFFERING: f64 = 0.01;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tandem-dmc-vision-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs the reference script with `args`; returns its stdout.
fn reference(args: &[&str]) -> String {
    let python = manifest().join("../.deps/venv/bin/python");
    assert!(python.is_file(), "no Python at {}: run deploy/bootstrap (it installs dm_control 1.0.50)", python.display());
    let run = Command::new(python).arg(manifest().join("tests/dmc_vision.py")).args(args).env("MUJOCO_GL", "egl").output().expect("the venv's Python starts");
    assert!(run.status.success(), "dmc_vision.py {args:?} failed:\n{}", String::from_utf8_lossy(&run.stderr));
    String::from_utf8(run.stdout).expect("UTF-8 output")
}

/// How two frames differ: the largest per-channel difference and the fraction of channel values
/// that differ at all.
#[derive(Debug, Clone, Copy)]
struct Diff {
    max_abs: u8,
    differing: f64,
    mean_abs: f64,
}

impl Diff {
    fn of(a: &[u8], b: &[u8]) -> Self {
        assert_eq!(a.len(), b.len(), "frame sizes");
        let d: Vec<u8> = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).collect();
        Diff {
            max_abs: d.iter().copied().max().unwrap_or(0),
            differing: d.iter().filter(|&&x| x > 0).count() as f64 / d.len() as f64,
            mean_abs: d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64,
        }
    }

    fn within_paper_tolerance(self) -> bool {
        self.max_abs <= PAPER_MAX_ABS && self.differing <= PAPER_MAX_DIFFERING
    }
}

impl std::fmt::Display for Diff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "max |Δ| {:3}, {:5.1}% differ, mean |Δ| {:6.3}", self.max_abs, 100.0 * self.differing, self.mean_abs)
    }
}

const ROW: usize = IMAGE_SIZE * 3;

fn flipped_vertically(frame: &[u8]) -> Vec<u8> {
    frame.chunks(ROW).rev().flatten().copied().collect()
}

fn flipped_horizontally(frame: &[u8]) -> Vec<u8> {
    frame.chunks(ROW).flat_map(|row| row.chunks(3).rev().flatten().copied()).collect()
}

fn start_state(dir: &Path) -> StartState {
    serde_json::from_str(&std::fs::read_to_string(dir.join("state.json")).unwrap()).expect("a start state")
}

/// Our env of `task` with `preset`, put into the state dm_control wrote into `dir`.
fn our_env(task: &str, dir: &Path, preset: RenderPreset) -> DmcEnv {
    let mut env = DmcEnv::with_obs(task, ACTION_REPEAT, ObsMode::Vision, preset).unwrap();
    assert_eq!(env.render_preset(), Some(preset));
    env.set_start(&start_state(dir)).unwrap();
    env
}

#[test]
fn paper_frames_match_dm_control_s_render_of_the_same_state_and_wrong_setups_do_not() {
    let out = scratch("reference");
    reference(&["frames", "--tasks", &TASKS.join(","), "--seed", "0", "--steps", "40", "--out", out.to_str().unwrap()]);
    for task in TASKS {
        let dir = out.join(task);
        let theirs = std::fs::read(dir.join("frame.rgb")).unwrap();
        let other_camera = std::fs::read(dir.join("frame_other_camera.rgb")).unwrap();
        assert_eq!(theirs.len(), IMAGE_SIZE * IMAGE_SIZE * 3);
        let mut paper_env = our_env(task, &dir, RenderPreset::Paper);
        let paper = paper_env.frame().unwrap().to_vec();
        let fast = our_env(task, &dir, RenderPreset::Fast).frame().unwrap().to_vec();
        let against = |name: &str, frame: &[u8]| {
            let d = Diff::of(frame, &theirs);
            println!("dmc/{task:<14} (camera {}) {name:<28} vs dm_control: {d}", camera_id(task));
            d
        };
        let matched = against("paper", &paper);
        let wrong = [
            ("camera 1 (dm_control)", against("camera 1 (dm_control)", &other_camera)),
            ("paper, flipped vertically", against("paper, flipped vertically", &flipped_vertically(&paper))),
            ("paper, flipped horizontally", against("paper, flipped horizontally", &flipped_horizontally(&paper))),
            ("fast", against("fast", &fast)),
        ];
        assert!(matched.within_paper_tolerance(), "dmc/{task}: our paper frame differs from dm_control's: {matched}");
        for (name, d) in wrong {
            assert!(!d.within_paper_tolerance(), "dmc/{task}: the tolerance does not tell {name} from dm_control's frame: {d}");
        }
        // The same state drawn again by the same renderer.
        paper_env.set_start(&start_state(&dir)).unwrap();
        assert_eq!(paper_env.frame().unwrap(), &paper[..], "dmc/{task}: one state, two paper frames");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn fast_frames_differ_from_paper_frames_and_repeat_exactly_under_the_same_seed_and_actions() {
    for task in ["cheetah_run", "quadruped_run"] {
        let make = |preset| DmcEnv::with_obs(task, ACTION_REPEAT, ObsMode::Vision, preset).unwrap();
        let (mut paper, mut fast, mut again) = (make(RenderPreset::Paper), make(RenderPreset::Fast), make(RenderPreset::Fast));
        let (first, first_again) = (fast.reset(5), again.reset(5));
        paper.reset(5);
        assert_eq!(first.obs, first_again.obs, "dmc/{task}: two fast envs, same seed: same first frame");
        let nu = match fast.action_spec() {
            proto::control::ActionSpec::Continuous { dim, .. } => dim as usize,
            other => panic!("{other:?}"),
        };
        let action: Vec<f32> = (0..nu).map(|i| if i % 2 == 0 { 0.7 } else { -0.4 }).collect();
        for _ in 0..3 {
            paper.step(&action);
            fast.step(&action);
            again.step(&action);
        }
        let fast_frame = fast.frame().unwrap();
        assert_eq!(again.frame().unwrap(), fast_frame, "dmc/{task}: same seed and actions, same fast frame");
        let Observation::Image(first) = first.obs else { panic!("vision gives images") };
        assert_ne!(&first[..], fast_frame, "dmc/{task}: the body moves in the frame");
        let d = Diff::of(fast_frame, paper.frame().unwrap());
        println!("dmc/{task}: fast vs paper, same state: {d}");
        assert!(!d.within_paper_tolerance(), "dmc/{task}: fast and paper frames are alike: {d}");
    }
}

#[test]
fn make_gives_64_by_64_rgb_frames_with_the_default_fast_preset() {
    let mut env = env::make("dmc/cheetah_run", ObsMode::Vision).unwrap();
    assert_eq!(env.obs_spec(), ObsSpec::Image { height: 64, width: 64, channels: 3 });
    let first = env.reset(2);
    let Observation::Image(pixels) = &first.obs else { panic!("vision gives images, got {:?}", first.obs) };
    assert_eq!(pixels.len(), 64 * 64 * 3);
    assert!(pixels.iter().any(|&p| p != pixels[0]), "the frame is not one flat colour");
    let mut fast = DmcEnv::with_obs("cheetah_run", ACTION_REPEAT, ObsMode::Vision, RenderPreset::Fast).unwrap();
    assert_eq!(fast.reset(2).obs, first.obs, "make's default preset is fast");
    let chosen = dmc::make_with("cheetah_run", ObsMode::Vision, RenderPreset::Paper).unwrap().unwrap();
    assert_eq!(chosen.obs_spec(), ObsSpec::Image { height: 64, width: 64, channels: 3 });
    assert!(dmc::make_with("cheetah_walk", ObsMode::Vision, RenderPreset::Paper).is_none());
}

#[test]
fn mujoco_warnings_go_to_the_log_not_to_a_file_in_the_working_directory() {
    // cheetah.xml's deprecated `settotalmass` makes MuJoCo warn while loading it.
    let dir = scratch("log");
    let run = Command::new(env!("CARGO_BIN_EXE_actor")).args(["bench", "--env", "dmc/cheetah_run", "--steps", "1"]).current_dir(&dir).output().unwrap();
    assert!(run.status.success(), "actor bench failed:\n{}", String::from_utf8_lossy(&run.stderr));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(!dir.join("MUJOCO_LOG.TXT").exists(), "MuJoCo wrote {}", dir.join("MUJOCO_LOG.TXT").display());
    assert!(!stdout.contains("settotalmass"), "MuJoCo printed its warning to stdout: {stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
