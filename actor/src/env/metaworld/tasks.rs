//! The eight tasks: each one's constants, `reset_model`, objects and `v2` reward, ported from
//! `metaworld/envs/sawyer_<task>_v3.py` (3.1.1). Where the package's code has a quirk that
//! shapes the numbers, the port keeps it and says so.
use std::f64::consts::PI;

use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::rewards::{caging, hamacher, long_tail, pad_cages, rect_prism, scipy_quat, xz_caging, Density};
use super::{add, dist, norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// The task `name` (the part after `metaworld/`), unbound.
pub(crate) fn make(name: &str) -> Option<Box<dyn Task>> {
    Some(match name {
        "assembly" => Box::new(Assembly::default()),
        "basketball" => Box::new(Basketball::default()),
        "button-press" => Box::new(ButtonPress::default()),
        "lever-pull" => Box::new(LeverPull::default()),
        "peg-insert-side" => Box::new(PegInsertSide::default()),
        "pick-place" => Box::new(PickPlace::default()),
        "soccer" => Box::new(Soccer::default()),
        "window-open" => Box::new(WindowOpen::default()),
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

macro_rules! ids {
    ($arm:expr, $kind:ident, $($name:literal),+) => {
        ($($arm.id(MjtObjBase::$kind, $name)?),+)
    };
}

// --- assembly ------------------------------------------------------------------------------------

/// `assembly-v3` (`SawyerNutAssemblyEnvV3`): put the round nut over the peg.
#[derive(Default)]
struct Assembly {
    nut_grasp: usize,
    nut: usize,
    nut_site: usize,
    peg: usize,
    peg_top: usize,
}

static ASSEMBLY: Spec = Spec {
    xml: "sawyer_assembly_peg.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6f32 as f64, 0.2f32 as f64],
    random_low: &[0.0, 0.6, 0.02, -0.1, 0.75, 0.1],
    random_high: &[0.0, 0.6, 0.02, 0.1, 0.85, 0.1],
    goal_low: [-0.1, 0.75, 0.1],
    goal_high: [0.1, 0.85, 0.1],
};

impl Task for Assembly {
    fn spec(&self) -> &'static Spec {
        &ASSEMBLY
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.nut_grasp, self.nut_site, self.peg_top) = ids!(arm, mjOBJ_SITE, "RoundNut-8", "RoundNut", "pegTop");
        (self.nut, self.peg) = ids!(arm, mjOBJ_BODY, "RoundNut", "peg");
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.1);
        episode.obj_init_pos = v3(&v[..3]);
        episode.target_pos = v3(&v[3..]);
        arm.set_object(episode.obj_init_pos);
        arm.set_body_pos(self.peg, sub(episode.target_pos, [0.0, 0.0, 0.05]));
        arm.set_site_pos(self.peg_top, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.nut_grasp), arm.data.xquat()[self.nut]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const WRENCH_HANDLE_LENGTH: f64 = 0.02;
        let hand = v3(&obs[..3]);
        let wrench = obj(obs);
        let wrench_center = arm.site_xpos(self.nut_site);
        let mut wrench_threshed = wrench;
        if (wrench[0] - hand[0]).abs() < WRENCH_HANDLE_LENGTH / 2.0 {
            wrench_threshed[0] = hand[0];
        }
        let ideal = [0.707, 0.0, 0.0, 0.707];
        let quat_error = norm(&[obs[7] - ideal[0], obs[8] - ideal[1], obs[9] - ideal[2], obs[10] - ideal[3]]);
        let reward_quat = (1.0 - quat_error / 0.4).max(0.0);
        let reward_grab = caging(arm, episode, action, wrench_threshed, 0.015, 0.02, 0.01, 0.01, Density::Medium);
        let (in_place, success) = assembly_in_place(wrench_center, episode.target_pos);
        let mut reward = (2.0 * reward_grab + 6.0 * in_place) * reward_quat;
        if success {
            reward = 10.0;
        }
        Evaluation { reward, success }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "peg"), (Field::SitePos, "pegTop")]
    }
}

/// `_reward_pos`: the nut's centre over the peg (aligned within 2 cm and below the peg's top).
fn assembly_in_place(wrench_center: Vec3, target: Vec3) -> (f64, bool) {
    let mut error = sub(target, wrench_center);
    let radius = norm(&error[..2]);
    let success = radius < 0.02 && error[2] > 0.0;
    let threshold = if success { 0.02 } else { 0.01 };
    let target_height = if radius > threshold { 0.02 * (radius - threshold).ln() + 0.2 } else { 0.0 };
    error[2] = target_height - wrench_center[2];
    let lifted = wrench_center[2] > 0.02 || radius < threshold;
    let scaled = norm(&[error[0], error[1], error[2] * 3.0]);
    let in_place = 0.1 * f64::from(u8::from(lifted)) + 0.9 * long_tail(scaled, 0.0, 0.02, 0.4);
    (in_place, success)
}

// --- basketball ----------------------------------------------------------------------------------

/// `basketball-v3`: lift the ball into the hoop.
#[derive(Default)]
struct Basketball {
    ball: usize,
    basket: usize,
    goal: usize,
}

static BASKETBALL: Spec = Spec {
    xml: "sawyer_basketball.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.6, 0.0299, -0.1, 0.85, 0.0],
    random_high: &[0.1, 0.7, 0.0301, 0.1, 0.9 + 1e-7, 0.0],
    goal_low: [-0.1, 0.85 - 0.083, 0.2499],
    goal_high: [0.1, 0.9 + 1e-7 - 0.083, 0.2501],
};

/// The ball's start height: `init_config["obj_init_pos"][2]`, a float32 0.03, kept by every reset.
const BASKETBALL_BALL_Z: f64 = 0.03f32 as f64;

impl Task for Basketball {
    fn spec(&self) -> &'static Spec {
        &BASKETBALL
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.ball, self.basket) = ids!(arm, mjOBJ_BODY, "bsktball", "basket_goal");
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.obj_init_pos = [v[0], v[1], BASKETBALL_BALL_Z];
        arm.set_body_pos(self.basket, v3(&v[3..]));
        arm.set_object(episode.obj_init_pos);
        // The package keeps a view of the goal site's position, sets the site's local position
        // to it, and goes on reading the view: the target is the site's position after each
        // forward pass (`goal` below), which this copy equals at the start.
        episode.target_pos = arm.site_xpos(self.goal);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.ball), arm.data.xquat()[self.ball]);
    }

    fn goal(&self, arm: &Arm, _episode: &Episode) -> Vec3 {
        arm.site_xpos(self.goal)
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.08;
        let ball = obj(obs);
        let mut target = arm.site_xpos(self.goal);
        target[2] = 0.3;
        let scaled = |p: Vec3| {
            let d = sub(p, target);
            norm(&[d[0], d[1], d[2] * 2.0])
        };
        let target_to_obj = scaled(ball);
        let in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, scaled(episode.obj_init_pos));
        let tcp_opened = obs[3];
        let tcp_to_obj = dist(ball, arm.tcp_center());
        let lifted = tcp_to_obj < 0.035 && tcp_opened > 0.0 && ball[2] - 0.01 > episode.obj_init_pos[2];
        let mut grasped = caging(arm, episode, action, ball, 0.025, 0.06, 0.01, 0.005, Density::High);
        if lifted {
            grasped = 1.0;
        }
        let mut reward = hamacher(grasped, in_place);
        if lifted {
            reward += 1.0 + 5.0 * in_place;
        }
        if target_to_obj < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: target_to_obj <= TARGET_RADIUS }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "basket_goal"), (Field::SitePos, "goal")]
    }
}

// --- button-press --------------------------------------------------------------------------------

/// `button-press-v3`: push the button in (along y).
#[derive(Default)]
struct ButtonPress {
    button: usize,
    box_body: usize,
    hole: usize,
    button_start: usize,
}

static BUTTON_PRESS: Spec = Spec {
    xml: "sawyer_button_press.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.85, 0.115],
    random_high: &[0.1, 0.9, 0.115],
    goal_low: HAND_LOW,
    goal_high: HAND_HIGH,
};

impl Task for ButtonPress {
    fn spec(&self) -> &'static Spec {
        &BUTTON_PRESS
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.button, self.box_body) = ids!(arm, mjOBJ_BODY, "button", "box");
        (self.hole, self.button_start) = ids!(arm, mjOBJ_SITE, "hole", "buttonStart");
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        arm.set_body_pos(self.box_body, episode.obj_init_pos);
        // `_set_obj_xyz(0)`: the button's slide joint (qpos 9) back to 0, at rest.
        arm.data.qpos_mut()[9] = 0.0;
        arm.data.qvel_mut()[9] = 0.0;
        arm.forward();
        episode.target_pos = arm.site_xpos(self.hole);
        episode.extra = [(episode.target_pos[1] - arm.site_xpos(self.button_start)[1]).abs(), 0.0, 0.0];
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, add(arm.body_xpos(self.button), [0.0, -0.193, 0.0]), arm.data.xquat()[self.button]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        let button = obj(obs);
        let tcp = arm.tcp_center();
        let tcp_to_obj = dist(button, tcp);
        let tcp_to_obj_init = dist(button, episode.init_tcp);
        let obj_to_target = (episode.target_pos[1] - button[1]).abs();
        let tcp_closed = obs[3].max(0.0);
        let near_button = long_tail(tcp_to_obj, 0.0, 0.05, tcp_to_obj_init);
        let pressed = long_tail(obj_to_target, 0.0, 0.005, episode.extra[0]);
        let mut reward = 2.0 * hamacher(tcp_closed, near_button);
        if tcp_to_obj <= 0.05 {
            reward += 8.0 * pressed;
        }
        Evaluation { reward, success: obj_to_target <= 0.02 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "box")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("obj_to_target_init", 1))
    }
}

// --- lever-pull ----------------------------------------------------------------------------------

/// `lever-pull-v3`: pull the lever up a quarter turn.
#[derive(Default)]
struct LeverPull {
    lever: usize,
    lever_start: usize,
    lever_geom: usize,
    goal: usize,
    axis_qpos: usize,
}

const LEVER_RADIUS: f64 = 0.2;

static LEVER_PULL: Spec = Spec {
    xml: "sawyer_lever_pull.xml",
    hand_low: [-0.5, 0.4, -0.15],
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.7, 0.0],
    random_high: &[0.1, 0.8, 0.0],
    goal_low: [-0.5, 0.4, -0.15],
    goal_high: HAND_HIGH,
};

impl Task for LeverPull {
    fn spec(&self) -> &'static Spec {
        &LEVER_PULL
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.lever = arm.id(MjtObjBase::mjOBJ_BODY, "lever")?;
        (self.lever_start, self.goal) = ids!(arm, mjOBJ_SITE, "leverStart", "goal");
        self.lever_geom = arm.id(MjtObjBase::mjOBJ_GEOM, "objGeom")?;
        let joint = arm.id(MjtObjBase::mjOBJ_JOINT, "LeverAxis")?;
        self.axis_qpos = arm.model().jnt_qposadr()[joint] as usize;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        // No forward pass follows: the first observation still sees the lever where it was.
        arm.set_body_pos(self.lever, episode.obj_init_pos);
        episode.extra = add(episode.obj_init_pos, [0.12, -LEVER_RADIUS, 0.25]);
        episode.target_pos = add(episode.obj_init_pos, [0.12, 0.0, 0.25 + LEVER_RADIUS]);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.lever_start), scipy_quat(&arm.data.geom_xmat()[self.lever_geom]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        let gripper = v3(&obs[..3]);
        let lever = obj(obs);
        let shoulder = |hand: Vec3, lever: Vec3| {
            let d = sub(add(hand, [0.0, 0.055, 0.07]), lever);
            norm(&[d[0] * 4.0, d[1], d[2] * 4.0])
        };
        let lever_pos_init = episode.extra;
        let ready_to_lift = long_tail(shoulder(gripper, lever), 0.0, 0.02, shoulder(episode.init_tcp, lever_pos_init));
        let lever_angle = -arm.data.qpos()[self.axis_qpos];
        let lever_error = (lever_angle - PI / 2.0).abs();
        let target = episode.target_pos;
        let in_place = long_tail(dist(lever, target), 0.0, 0.04, dist(lever_pos_init, target));
        Evaluation { reward: 10.0 * hamacher(ready_to_lift, in_place), success: lever_error <= PI / 24.0 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "lever"), (Field::SitePos, "goal")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("lever_pos_init", 3))
    }
}

// --- peg-insert-side -----------------------------------------------------------------------------

/// `peg-insert-side-v3`: insert the peg sideways into the box's hole.
#[derive(Default)]
struct PegInsertSide {
    peg_grasp: usize,
    peg_head: usize,
    box_body: usize,
    goal: usize,
    collision: [usize; 4],
}

static PEG_INSERT_SIDE: Spec = Spec {
    xml: "sawyer_peg_insertion_side.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6, 0.2],
    random_low: &[0.0, 0.5, 0.02, -0.35, 0.4, -0.001],
    random_high: &[0.2, 0.7, 0.02, -0.25, 0.7, 0.001],
    goal_low: [-0.35 + 0.03, 0.4, -0.001 + 0.13],
    goal_high: [-0.25 + 0.03, 0.7, 0.001 + 0.13],
};

impl Task for PegInsertSide {
    fn spec(&self) -> &'static Spec {
        &PEG_INSERT_SIDE
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.peg_grasp, self.peg_head, self.goal) = ids!(arm, mjOBJ_SITE, "pegGrasp", "pegHead", "goal");
        self.box_body = arm.id(MjtObjBase::mjOBJ_BODY, "box")?;
        let (a, b, c, d) = ids!(
            arm,
            mjOBJ_SITE,
            "bottom_right_corner_collision_box_1",
            "top_left_corner_collision_box_1",
            "bottom_right_corner_collision_box_2",
            "top_left_corner_collision_box_2"
        );
        self.collision = [a, b, c, d];
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.1);
        episode.obj_init_pos = v3(&v[..3]);
        // Read before the peg moves: the head where the hand's settling left it.
        episode.extra = arm.site_xpos(self.peg_head);
        arm.set_object(episode.obj_init_pos);
        let pos_box = v3(&v[3..]);
        arm.set_body_pos(self.box_body, pos_box);
        episode.target_pos = add(pos_box, [0.03, 0.0, 0.13]);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.peg_grasp), scipy_quat(&arm.data.site_xmat()[self.peg_grasp]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.07;
        let peg = obj(obs);
        let head = arm.site_xpos(self.peg_head);
        let tcp_opened = obs[3];
        let target = episode.target_pos;
        let tcp_to_obj = dist(peg, arm.tcp_center());
        let scaled = |p: Vec3| {
            let d = sub(p, target);
            norm(&[d[0], d[1] * 2.0, d[2] * 2.0])
        };
        let obj_to_target = scaled(head);
        let mut in_place = long_tail(obj_to_target, 0.0, TARGET_RADIUS, scaled(episode.extra));
        let [brc1, tlc1, brc2, tlc2] = self.collision.map(|s| arm.site_xpos(s));
        let boxes = hamacher(rect_prism(head, brc2, tlc2), rect_prism(head, brc1, tlc1));
        in_place = hamacher(in_place, boxes);
        let lifted = tcp_to_obj < 0.08 && tcp_opened > 0.0 && peg[2] - 0.01 > episode.obj_init_pos[2];
        let mut grasped = caging(arm, episode, action, peg, 0.0075, 0.03, 0.01, 0.005, Density::High);
        if lifted {
            grasped = 1.0;
        }
        let mut reward = hamacher(grasped, in_place);
        if lifted {
            reward += 1.0 + 5.0 * in_place;
        }
        if obj_to_target <= 0.07 {
            reward = 10.0;
        }
        Evaluation { reward, success: obj_to_target <= 0.07 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "box"), (Field::SitePos, "goal")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("peg_head_pos_init", 3))
    }
}

// --- pick-place ----------------------------------------------------------------------------------

/// `pick-place-v3`: pick the puck up and place it at the goal.
#[derive(Default)]
struct PickPlace {
    puck: usize,
    puck_geom: usize,
    goal: usize,
}

static PICK_PLACE: Spec = Spec {
    xml: "sawyer_pick_place_v3.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6, 0.2],
    random_low: &[-0.1, 0.6, 0.02, -0.1, 0.8, 0.05],
    random_high: &[0.1, 0.7, 0.02, 0.1, 0.9, 0.3],
    goal_low: [-0.1, 0.8, 0.05],
    goal_high: [0.1, 0.9, 0.3],
};

impl Task for PickPlace {
    fn spec(&self) -> &'static Spec {
        &PICK_PLACE
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.puck = arm.id(MjtObjBase::mjOBJ_BODY, "obj")?;
        self.puck_geom = arm.id(MjtObjBase::mjOBJ_GEOM, "objGeom")?;
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.target_pos = v3(&v[3..]);
        episode.obj_init_pos = v3(&v[..3]);
        arm.set_object(episode.obj_init_pos);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.puck), scipy_quat(&arm.data.geom_xmat()[self.puck_geom]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.05;
        let puck = obj(obs);
        let tcp_opened = obs[3];
        let target = episode.target_pos;
        let obj_to_target = dist(puck, target);
        let tcp_to_obj = dist(puck, arm.tcp_center());
        let in_place = long_tail(obj_to_target, 0.0, TARGET_RADIUS, dist(episode.obj_init_pos, target));
        let grasped = own_caging(arm, episode, action, puck, 0.015, 0.05, Grip::Hamacher);
        let mut reward = hamacher(grasped, in_place);
        if tcp_to_obj < 0.02 && tcp_opened > 0.0 && puck[2] - 0.01 > episode.obj_init_pos[2] {
            reward += 1.0 + 5.0 * in_place;
        }
        if obj_to_target < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: obj_to_target <= 0.07 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::SitePos, "goal")]
    }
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

// --- soccer --------------------------------------------------------------------------------------

/// `soccer-v3`: push the ball into the goal.
#[derive(Default)]
struct Soccer {
    ball: usize,
    goal_body: usize,
    goal: usize,
}

static SOCCER: Spec = Spec {
    xml: "sawyer_soccer.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.6, 0.2],
    random_low: &[-0.1, 0.6, 0.03, -0.1, 0.8, 0.0],
    random_high: &[0.1, 0.7, 0.03, 0.1, 0.9, 0.0],
    goal_low: [-0.1, 0.8, 0.0],
    goal_high: [0.1, 0.9, 0.0],
};

impl Task for Soccer {
    fn spec(&self) -> &'static Spec {
        &SOCCER
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        (self.ball, self.goal_body) = ids!(arm, mjOBJ_BODY, "soccer_ball", "goal_whole");
        self.goal = arm.id(MjtObjBase::mjOBJ_SITE, "goal")?;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        let v = draw_until(draw, |v| xy_dist(&v[..2], &v[3..5]) >= 0.15);
        episode.target_pos = v3(&v[3..]);
        episode.obj_init_pos = [v[0], v[1], 0.03];
        arm.set_body_pos(self.goal_body, episode.target_pos);
        arm.set_object(episode.obj_init_pos);
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.body_xpos(self.ball), scipy_quat(&arm.data.xmat()[self.ball]));
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation {
        const OBJ_RADIUS: f64 = 0.013;
        const TARGET_RADIUS: f64 = 0.07;
        let ball = obj(obs);
        let target = episode.target_pos;
        let x_scaled = |a: Vec3, b: Vec3| {
            let d = sub(a, b);
            norm(&[d[0] * 3.0, d[1], d[2]])
        };
        let target_to_obj = x_scaled(ball, target);
        // The package's margin is measured from the ball *now* to its start.
        let mut in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, x_scaled(ball, episode.obj_init_pos));
        let goal_line = target[1] - 0.1;
        if ball[1] > goal_line && (ball[0] - target[0]).abs() > 0.1 {
            in_place = (in_place - 2.0 * ((ball[1] - goal_line) / (1.0 - goal_line))).clamp(0.0, 1.0);
        }
        let grasped = own_caging(arm, episode, action, ball, OBJ_RADIUS, 0.05, Grip::Pads);
        let mut reward = 3.0 * grasped + 6.5 * in_place;
        if target_to_obj < TARGET_RADIUS {
            reward = 10.0;
        }
        Evaluation { reward, success: dist(ball, target) <= 0.07 }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "goal_whole"), (Field::SitePos, "goal")]
    }
}

// --- window-open ---------------------------------------------------------------------------------

/// `window-open-v3`: slide the window open along x.
#[derive(Default)]
struct WindowOpen {
    window: usize,
    handle: usize,
    goal: usize,
    slide_qpos: usize,
}

static WINDOW_OPEN: Spec = Spec {
    xml: "sawyer_window_horizontal.xml",
    hand_low: HAND_LOW,
    hand_high: HAND_HIGH,
    hand_init_pos: [0.0, 0.4f32 as f64, 0.2f32 as f64],
    random_low: &[-0.1, 0.7, 0.16],
    random_high: &[0.1, 0.9, 0.16],
    goal_low: HAND_LOW,
    goal_high: HAND_HIGH,
};

impl Task for WindowOpen {
    fn spec(&self) -> &'static Spec {
        &WINDOW_OPEN
    }

    fn bind(&mut self, arm: &Arm) -> Result<(), String> {
        self.window = arm.id(MjtObjBase::mjOBJ_BODY, "window")?;
        (self.handle, self.goal) = ids!(arm, mjOBJ_SITE, "handleOpenStart", "goal");
        let joint = arm.id(MjtObjBase::mjOBJ_JOINT, "window_slide")?;
        self.slide_qpos = arm.model().jnt_qposadr()[joint] as usize;
        Ok(())
    }

    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>) {
        episode.obj_init_pos = v3(&draw());
        episode.target_pos = add(episode.obj_init_pos, [0.2, 0.0, 0.0]);
        arm.set_body_pos(self.window, episode.obj_init_pos);
        // No forward pass between: the handle where the window was.
        episode.extra = arm.site_xpos(self.handle);
        arm.data.qpos_mut()[self.slide_qpos] = 0.0;
        arm.set_site_pos(self.goal, episode.target_pos);
    }

    fn objects(&self, arm: &Arm, out: &mut [f64; 14]) {
        pos_quat(out, arm.site_xpos(self.handle), [0.0; 4]);
    }

    fn evaluate(&self, arm: &Arm, episode: &Episode, _obs: &[f64; OBS_DIM], _action: &[f64]) -> Evaluation {
        const TARGET_RADIUS: f64 = 0.05;
        const HANDLE_RADIUS: f64 = 0.02;
        let handle = arm.site_xpos(self.handle);
        let target = episode.target_pos;
        let target_to_obj = (handle[0] - target[0]).abs();
        let target_to_obj_init = (episode.obj_init_pos[0] - target[0]).abs();
        let in_place = long_tail(target_to_obj, 0.0, TARGET_RADIUS, (target_to_obj_init - TARGET_RADIUS).abs());
        let tcp_to_obj = dist(handle, arm.tcp_center());
        let tcp_to_obj_init = dist(episode.extra, episode.init_tcp);
        let reach = long_tail(tcp_to_obj, 0.0, HANDLE_RADIUS, (tcp_to_obj_init - HANDLE_RADIUS).abs());
        Evaluation { reward: 10.0 * hamacher(reach, in_place), success: target_to_obj <= TARGET_RADIUS }
    }

    fn fields(&self) -> &'static [(Field, &'static str)] {
        &[(Field::BodyPos, "window"), (Field::SitePos, "goal")]
    }

    fn extra(&self) -> Option<(&'static str, usize)> {
        Some(("window_handle_pos_init", 3))
    }
}
