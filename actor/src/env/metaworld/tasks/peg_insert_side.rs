//! The task `peg-insert-side`, from `metaworld/envs/sawyer_peg_insertion_side_v3.py`.
use mujoco_rs::wrappers::mj_model::MjtObjBase;

use super::{draw_until, obj, pos_quat, v3, xy_dist, HAND_HIGH, HAND_LOW};
use crate::env::metaworld::rewards::{caging, hamacher, long_tail, rect_prism, scipy_quat, Density};
use crate::env::metaworld::{add, dist, norm, sub, Arm, Episode, Evaluation, Field, Spec, Task, Vec3, OBS_DIM};

/// `peg-insert-side-v3`: insert the peg sideways into the box's hole.
#[derive(Default)]
pub(super) struct PegInsertSide {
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
