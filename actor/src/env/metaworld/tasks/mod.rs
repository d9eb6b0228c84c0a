//! The eight tasks: each one's constants, `reset_model`, objects and `v2` reward, ported from
//! `metaworld/envs/sawyer_<task>_v3.py` (3.1.1). Where the package's code has a quirk that
//! shapes the numbers, the port keeps it and says so.
//!
//! One file per task (`assembly.rs`, `basketball.rs`, …); here the registry (`make`) and what
//! several tasks share: the default hand box, reading the object off the observation, the
//! package's rejection loops, and the own caging reward of pick-place and soccer.
use super::rewards::{hamacher, pad_cages, xz_caging};
use super::{norm, Arm, Episode, Task, Vec3, OBS_DIM};

/// The ids of the `$kind` objects named, in order (`?` on the first missing one).
macro_rules! ids {
    ($arm:expr, $kind:ident, $($name:literal),+) => {
        ($($arm.id(mujoco_rs::wrappers::mj_model::MjtObjBase::$kind, $name)?),+)
    };
}

mod assembly;
mod basketball;
mod button_press;
mod lever_pull;
mod peg_insert_side;
mod pick_place;
mod soccer;
mod window_open;

/// The task `name` (the part after `metaworld/`), unbound.
pub(crate) fn make(name: &str) -> Option<Box<dyn Task>> {
    Some(match name {
        "assembly" => Box::new(assembly::Assembly::default()),
        "basketball" => Box::new(basketball::Basketball::default()),
        "button-press" => Box::new(button_press::ButtonPress::default()),
        "lever-pull" => Box::new(lever_pull::LeverPull::default()),
        "peg-insert-side" => Box::new(peg_insert_side::PegInsertSide::default()),
        "pick-place" => Box::new(pick_place::PickPlace::default()),
        "soccer" => Box::new(soccer::Soccer::default()),
        "window-open" => Box::new(window_open::WindowOpen::default()),
        _ => return None,
    })
}

const HAND_LOW: Vec3 = [-0.5, 0.4, 0.05];
const HAND_HIGH: Vec3 = [0.5, 1.0, 0.5];

fn obj(obs: &[f64; OBS_DIM]) -> Vec3 {
    [obs[4], obs[5], obs[6]]
}

fn xy_dist(a: &[f64], b: &[f64]) -> f64 {
    norm(&[a[0] - b[0], a[1] - b[1]])
}

fn v3(v: &[f64]) -> Vec3 {
    [v[0], v[1], v[2]]
}

/// Draws until `accept` holds (the package's rejection loops).
fn draw_until(draw: &mut dyn FnMut() -> Vec<f64>, accept: impl Fn(&[f64]) -> bool) -> Vec<f64> {
    loop {
        let v = draw();
        if accept(&v) {
            return v;
        }
    }
}

fn pos_quat(out: &mut [f64; 14], pos: Vec3, quat: [f64; 4]) {
    out[..3].copy_from_slice(&pos);
    out[3..7].copy_from_slice(&quat);
}

/// How pick-place's and soccer's own caging rewards combine caging and gripping.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Grip {
    /// pick-place: the gripper's closing, Hamacher-combined with the caging, averaged with it.
    Hamacher,
    /// soccer: the pads gripping the ball within 1 cm of its radius, averaged with the caging.
    Pads,
}

/// The caging overrides of pick-place and soccer.
fn own_caging(arm: &Arm, episode: &Episode, action: &[f64], obj: Vec3, obj_radius: f64, pad_success_margin: f64, grip: Grip) -> f64 {
    let (left, right) = pad_cages(arm, obj, obj_radius, pad_success_margin, pad_success_margin);
    let caging_y = hamacher(left, right);
    let caged = hamacher(caging_y, xz_caging(arm, episode, obj, 0.005));
    match grip {
        Grip::Hamacher => {
            let gripper_closed = action[3].clamp(0.0, 1.0);
            let gripping = if caged > 0.97 { gripper_closed } else { 0.0 };
            (hamacher(caged, gripping) + caged) / 2.0
        }
        Grip::Pads => {
            let (left, right) = pad_cages(arm, obj, obj_radius, obj_radius + 0.01, pad_success_margin);
            let gripping = if caged > 0.95 { hamacher(right, left) } else { 0.0 };
            (caged + gripping) / 2.0
        }
    }
}
