//! The reward pieces the `v2` rewards share (`metaworld/utils/reward_utils.py` and
//! `SawyerXYZEnv._gripper_caging_reward`), and scipy's matrix-to-quaternion conversion that some
//! tasks observe their object's orientation with.
//!
//! `tolerance` is dm_control's, which the package copied: [`crate::env::mujoco::rewards::tolerance`].
use super::{dist, norm, Arm, Episode, Vec3};
pub(crate) use crate::env::mujoco::rewards::{tolerance as tol, Sigmoid};

/// `tolerance(x, bounds=(lo, hi), margin, sigmoid="long_tail")` with the default value 0.1 at the
/// margin: the only form the eight tasks use.
pub(crate) fn long_tail(x: f64, lo: f64, hi: f64, margin: f64) -> f64 {
    tol(x, lo, hi, margin, Sigmoid::LongTail, 0.1)
}

/// The Hamacher t-norm `ab / (a + b − ab)` (0 where both are 0).
pub(crate) fn hamacher(a: f64, b: f64) -> f64 {
    let denominator = a + b - a * b;
    if denominator > 0.0 {
        a * b / denominator
    } else {
        0.0
    }
}

/// `rect_prism_tolerance`: inside the box spanned by `zero` and `one`, the product of the
/// fractional distances from `zero` along each axis; 1 outside it.
pub(crate) fn rect_prism(curr: Vec3, zero: Vec3, one: Vec3) -> f64 {
    let within = |a: f64, b: f64, c: f64| if c >= b { b <= a && a <= c } else { c <= a && a <= b };
    if (0..3).all(|k| within(curr[k], zero[k], one[k])) {
        (0..3).map(|k| (curr[k] - zero[k]) / (one[k] - zero[k])).product()
    } else {
        1.0
    }
}

/// How dense the base class's caging reward is made.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Density {
    /// Averaged with the caging term.
    High,
    /// Averaged with a reach term.
    Medium,
}

/// The base class's `_gripper_caging_reward` (the tasks without an override of their own): the
/// fingers' pads caging the object in y, the finger centre over it in x–z, the fingers closing.
/// The pads are where they are now: the package reads them through a live view.
#[allow(clippy::too_many_arguments)]
pub(crate) fn caging(
    arm: &Arm,
    episode: &Episode,
    action: &[f64],
    obj: Vec3,
    obj_radius: f64,
    pad_success_thresh: f64,
    object_reach_radius: f64,
    xz_thresh: f64,
    density: Density,
) -> f64 {
    let init = episode.obj_init_pos;
    let pads = [arm.left_pad()[1], arm.right_pad()[1]];
    let cage = |pad: f64| {
        let margin = ((pad - init[1]).abs() - pad_success_thresh).abs();
        long_tail((pad - obj[1]).abs(), obj_radius, pad_success_thresh, margin)
    };
    let caging_y = hamacher(cage(pads[0]), cage(pads[1]));
    let tcp = arm.tcp_center();
    let xz = |a: Vec3, b: Vec3| norm(&[a[0] - b[0], a[2] - b[2]]);
    let xz_margin = xz(init, episode.init_tcp) - xz_thresh;
    let caging_xz = long_tail(xz(tcp, obj), 0.0, xz_thresh, xz_margin);
    let gripper_closed = action[3].clamp(0.0, 1.0);
    let caged = hamacher(caging_y, caging_xz);
    let gripping = if caged > 0.97 { gripper_closed } else { 0.0 };
    let caged_and_gripping = hamacher(caged, gripping);
    match density {
        Density::High => (caged_and_gripping + caged) / 2.0,
        Density::Medium => {
            let reach_margin = (dist(init, episode.init_tcp) - object_reach_radius).abs();
            let reach = long_tail(dist(obj, tcp), 0.0, object_reach_radius, reach_margin);
            (caged_and_gripping + reach) / 2.0
        }
    }
}

/// The y-caging of pick-place's and soccer's own overrides: each pad's y distance to the object
/// against bounds `(obj_radius, hi)`, with a margin from the pad's distance to the object's
/// start. Returns (left, right).
pub(crate) fn pad_cages(arm: &Arm, obj: Vec3, obj_radius: f64, hi: f64, pad_success_margin: f64) -> (f64, f64) {
    let (left, right) = (arm.left_pad(), arm.right_pad());
    // As in the package, the "initial" pads are the pads now (it keeps views, not copies).
    let right_margin = ((obj[1] - right[1]).abs() - pad_success_margin).abs();
    let left_margin = ((obj[1] - left[1]).abs() - pad_success_margin).abs();
    let right_cage = long_tail(obj[1] - right[1], obj_radius, hi, right_margin);
    let left_cage = long_tail(left[1] - obj[1], obj_radius, hi, left_margin);
    (left_cage, right_cage)
}

/// x–z distance of the finger centre to the object, and its margin from the episode start, as
/// pick-place's and soccer's overrides compute them.
pub(crate) fn xz_caging(arm: &Arm, episode: &Episode, obj: Vec3, x_z_success_margin: f64) -> f64 {
    let tcp = arm.tcp_center();
    let xz = |a: Vec3, b: Vec3| norm(&[a[0] - b[0], 0.0, a[2] - b[2]]);
    let margin = xz(episode.obj_init_pos, episode.init_tcp) - x_z_success_margin;
    long_tail(xz(tcp, obj), 0.0, x_z_success_margin, margin)
}

/// scipy's `Rotation.from_matrix(m).as_quat()` for a rotation matrix (row-major): the
/// quaternion (x, y, z, w) from the largest of the diagonal and the trace, normalised; its sign
/// as that branch gives it (no canonical form).
pub(crate) fn scipy_quat(m: &[f64; 9]) -> [f64; 4] {
    let at = |i: usize, j: usize| m[3 * i + j];
    let trace = at(0, 0) + at(1, 1) + at(2, 2);
    let decision = [at(0, 0), at(1, 1), at(2, 2), trace];
    // numpy's argmax: the first of equal maxima.
    let mut choice = 0;
    for k in 1..4 {
        if decision[k] > decision[choice] {
            choice = k;
        }
    }
    let mut q = [0.0; 4];
    if choice < 3 {
        let i = choice;
        let (j, k) = ((i + 1) % 3, (i + 2) % 3);
        q[i] = 1.0 - trace + 2.0 * at(i, i);
        q[j] = at(j, i) + at(i, j);
        q[k] = at(k, i) + at(i, k);
        q[3] = at(k, j) - at(j, k);
    } else {
        q[0] = at(2, 1) - at(1, 2);
        q[1] = at(0, 2) - at(2, 0);
        q[2] = at(1, 0) - at(0, 1);
        q[3] = 1.0 + trace;
    }
    let n = norm(&q);
    q.map(|x| x / n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scipy_quat_of_a_quarter_turn_about_z_and_of_the_identity() {
        // Rotation.from_matrix([[0,-1,0],[1,0,0],[0,0,1]]).as_quat() = [0, 0, 0.7071…, 0.7071…]
        let q = scipy_quat(&[0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!(q.iter().zip([0.0, 0.0, h, h]).all(|(a, b)| (a - b).abs() < 1e-15), "{q:?}");
        assert_eq!(scipy_quat(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]), [0.0, 0.0, 0.0, 1.0]);
        // A half turn about x takes the diagonal branch: [1, 0, 0, 0].
        assert_eq!(scipy_quat(&[1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]), [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn hamacher_and_the_prism_follow_the_package() {
        assert_eq!(hamacher(0.0, 0.0), 0.0);
        assert_eq!(hamacher(1.0, 0.3), 0.3);
        assert!((hamacher(0.5, 0.5) - 1.0 / 3.0).abs() < 1e-15);
        assert_eq!(rect_prism([2.0, 0.0, 0.0], [0.0; 3], [1.0; 3]), 1.0);
        assert!((rect_prism([0.5, 0.5, 0.5], [0.0; 3], [1.0; 3]) - 0.125).abs() < 1e-15);
    }
}
