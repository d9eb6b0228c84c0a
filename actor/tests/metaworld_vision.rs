//! `vision` observations of the Metaworld tasks against the package's own renderer.
//!
//! `tests/metaworld_vision.py` steps each task in the package (seeded random actions), writes the
//! state (`actor replay`'s S.json) and the frame the package draws from it, `env.render()` at
//! 64×64 from `corner2` moved to (0.75, 0.075, 0.7) as the DreamerV3-family wrappers move it
//! (gymnasium's renderer: MuJoCo's default visual options, the image turned top row first), plus
//! the frame of another camera (`corner`). We put the same state into our env
//! (`MetaworldEnv::set_start`) with the `paper` preset and compare pixels, with the DMC vision
//! check's tolerance (`dmc_vision.rs`: ≤ 2 levels per channel on ≤ 1% of the values), which
//! must *reject* the other camera, the frame flipped either way and the `fast` preset.
//!
//! corner2 looks at the table from above with its image's up pointing down in the world, so the
//! package's frames, and ours, show the table at the top and the gripper pointing up.
use std::path::{Path, PathBuf};
use std::process::Command;

use actor::env::metaworld::replay::StartState;
use actor::env::metaworld::{MetaworldEnv, IDS};
use actor::env::mujoco::render::IMAGE_SIZE;
use actor::env::{self, Observation};
use proto::config::{ObsMode, RenderPreset};
use proto::control::ObsSpec;

mod common;

const MAX_ABS: u8 = 2;
const MAX_DIFFERING: f64 = 0.01;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    common::scratch("metaworld-vision", name)
}

fn reference(args: &[&str]) -> String {
    let run = Command::new(common::python("metaworld 3.1.1"))
        .arg(manifest().join("tests/metaworld_vision.py"))
        .args(args)
        .env("MUJOCO_GL", "egl")
        .output()
        .expect("the venv's Python starts");
    assert!(run.status.success(), "metaworld_vision.py {args:?} failed:\n{}", String::from_utf8_lossy(&run.stderr));
    String::from_utf8(run.stdout).expect("UTF-8 output")
}

/// The largest per-channel difference and the fraction of channel values that differ at all.
fn diff(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len(), "frame sizes");
    let d: Vec<u8> = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).collect();
    (d.iter().copied().max().unwrap_or(0), d.iter().filter(|&&x| x > 0).count() as f64 / d.len() as f64)
}

fn within((max_abs, differing): (u8, f64)) -> bool {
    max_abs <= MAX_ABS && differing <= MAX_DIFFERING
}

const ROW: usize = IMAGE_SIZE * 3;

fn flipped_vertically(frame: &[u8]) -> Vec<u8> {
    frame.chunks(ROW).rev().flatten().copied().collect()
}

fn flipped_horizontally(frame: &[u8]) -> Vec<u8> {
    frame.chunks(ROW).flat_map(|row| row.chunks(3).rev().flatten().copied()).collect()
}

fn frame_of(task: &str, dir: &Path, preset: RenderPreset) -> Vec<u8> {
    let start: StartState = serde_json::from_str(&std::fs::read_to_string(dir.join("S.json")).unwrap()).expect("a start state");
    let mut env = MetaworldEnv::new(task, ObsMode::Vision, preset).unwrap();
    env.set_start(&start).unwrap();
    env.frame().unwrap().to_vec()
}

#[test]
fn paper_frames_match_the_package_s_render_of_the_same_state_and_wrong_setups_do_not() {
    let out = scratch("reference");
    reference(&["frames", "--seed", "0", "--steps", "20", "--out", out.to_str().unwrap()]);
    for id in IDS {
        let task = id.strip_prefix("metaworld/").unwrap();
        let dir = out.join(task);
        let theirs = std::fs::read(dir.join("frame.rgb")).unwrap();
        let other_camera = std::fs::read(dir.join("frame_other_camera.rgb")).unwrap();
        assert_eq!(theirs.len(), IMAGE_SIZE * IMAGE_SIZE * 3);
        let paper = frame_of(task, &dir, RenderPreset::Paper);
        let fast = frame_of(task, &dir, RenderPreset::Fast);
        let against = |name: &str, frame: &[u8]| {
            let d = diff(frame, &theirs);
            println!("{id:<26} {name:<28} vs the package: max |Δ| {:3}, {:5.1}% differ", d.0, 100.0 * d.1);
            d
        };
        let matched = against("paper", &paper);
        assert!(within(matched), "{id}: our paper frame differs from the package's: {matched:?}");
        for (name, frame) in [
            ("camera corner (the package)", other_camera),
            ("paper, flipped vertically", flipped_vertically(&paper)),
            ("paper, flipped horizontally", flipped_horizontally(&paper)),
            ("fast", fast),
        ] {
            let d = against(name, &frame);
            assert!(!within(d), "{id}: the tolerance does not tell {name} from the package's frame: {d:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn vision_gives_64_by_64_frames_that_move_with_the_arm_and_repeat_under_the_same_seed() {
    let mut a = env::make("metaworld/pick-place", ObsMode::Vision).unwrap();
    let mut b = env::make("metaworld/pick-place", ObsMode::Vision).unwrap();
    assert_eq!(a.obs_spec(), ObsSpec::Image { height: 64, width: 64, channels: 3 });
    let (first, again) = (a.reset(4), b.reset(4));
    assert_eq!(first.obs, again.obs);
    let Observation::Image(first) = first.obs else { panic!("vision gives images") };
    assert!(first.iter().any(|&p| p != first[0]), "the frame is not one flat colour");
    let (mut sa, mut sb) = (None, None);
    for _ in 0..10 {
        sa = Some(a.step(&[1.0, -1.0, 1.0, 1.0]).obs);
        sb = Some(b.step(&[1.0, -1.0, 1.0, 1.0]).obs);
    }
    assert_eq!(sa, sb, "same seed and actions, same frame");
    let Some(Observation::Image(moved)) = sa else { panic!("vision gives images") };
    assert_ne!(moved, first, "the arm moves in the frame");
}
