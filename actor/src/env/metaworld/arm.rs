//! The Sawyer arm: the package's model loaded with its welds fixed, its mocap control and the
//! positions the observations and rewards read.
use std::path::Path;

use mujoco_rs::mujoco_c::{mj_kinematics, mj_step, mjtWarning};
use mujoco_rs::wrappers::mj_model::{MjtEq, MjtObjBase};
use mujoco_rs::wrappers::{MjData, MjModel};

use super::{dist, Vec3, ACTION_SCALE, FRAME_SKIP, WELD_DATA};

/// The mocap quaternion the package sets (not normalised; MuJoCo normalises its own copy).
const MOCAP_QUAT: [f64; 4] = [1.0, 0.0, 1.0, 0.0];
/// `_reset_hand`'s iterations of `frame_skip` steps.
const RESET_HAND_STEPS: usize = 50;

/// The Sawyer arm's simulator, stepped the way the package steps it.
pub(crate) struct Arm {
    pub(crate) data: MjData<Box<MjModel>>,
    pub(super) mocap: usize,
    hand: usize,
    right_claw: usize,
    left_claw: usize,
    left_pad: usize,
    right_pad: usize,
    right_effector: usize,
    left_effector: usize,
    /// The task's hand box, where the mocap is held.
    pub(super) mocap_low: Vec3,
    pub(super) mocap_high: Vec3,
    /// MuJoCo steps taken since the data was made.
    pub(crate) physics_steps: u64,
}

impl Arm {
    pub(super) fn load(path: &Path, hand_low: Vec3, hand_high: Vec3) -> Result<Self, String> {
        let mut model = MjModel::from_xml(path).map_err(|e| format!("MuJoCo could not load {}: {e}", path.display()))?;
        let welds: Vec<usize> = (0..model.eq_type().len()).filter(|&i| model.eq_type()[i] == MjtEq::mjEQ_WELD).collect();
        // SAFETY: only values change, no size, index or address table.
        let eq_data = unsafe { model.eq_data_mut() };
        for i in welds {
            eq_data[i] = WELD_DATA;
        }
        let id = |kind: MjtObjBase, name: &str| model.name_to_id(kind, name).ok_or_else(|| format!("{} has no {kind:?} named {name:?}", path.display()));
        let body = |name: &str| id(MjtObjBase::mjOBJ_BODY, name);
        let site = |name: &str| id(MjtObjBase::mjOBJ_SITE, name);
        let mocap_body = body("mocap")?;
        let mocap = usize::try_from(model.body_mocapid()[mocap_body]).map_err(|_| "the body \"mocap\" is not a mocap body".to_string())?;
        let (hand, right_claw, left_claw) = (body("hand")?, body("rightclaw")?, body("leftclaw")?);
        let (left_pad, right_pad) = (body("leftpad")?, body("rightpad")?);
        let (right_effector, left_effector) = (site("rightEndEffector")?, site("leftEndEffector")?);
        let mut data = MjData::new(Box::new(model));
        data.forward();
        Ok(Self {
            data,
            mocap,
            hand,
            right_claw,
            left_claw,
            left_pad,
            right_pad,
            right_effector,
            left_effector,
            mocap_low: hand_low,
            mocap_high: hand_high,
            physics_steps: 0,
        })
    }

    pub(crate) fn model(&self) -> &MjModel {
        self.data.model()
    }

    pub(crate) fn id(&self, kind: MjtObjBase, name: &str) -> Result<usize, String> {
        self.model().name_to_id(kind, name).ok_or_else(|| format!("the model has no {kind:?} named {name:?}"))
    }

    /// gymnasium's `do_simulation`: the two finger controls, then `frame_skip` `mj_step`s.
    pub(super) fn simulate(&mut self, grip: f64) {
        self.data.ctrl_mut().copy_from_slice(&[grip, -grip]);
        for _ in 0..FRAME_SKIP {
            // SAFETY: model and data belong together.
            unsafe { mj_step(self.data.model().ffi(), self.data.ffi_mut()) };
        }
        self.physics_steps += FRAME_SKIP as u64;
    }

    /// `set_xyz_action`: moves the mocap by the clipped action, held in the hand box.
    pub(super) fn move_mocap(&mut self, action: &[f64]) {
        let (lo, hi) = (self.mocap_low, self.mocap_high);
        let pos = &mut self.data.mocap_pos_mut()[self.mocap];
        for k in 0..3 {
            pos[k] = (pos[k] + action[k].clamp(-1.0, 1.0) * ACTION_SCALE).clamp(lo[k], hi[k]);
        }
        self.data.mocap_quat_mut()[self.mocap] = MOCAP_QUAT;
    }

    pub(crate) fn forward(&mut self) {
        self.data.forward();
    }

    /// The positions and orientations of the current state (`mj_kinematics`): all that the
    /// observation and reward read. The package runs a whole `mj_forward` after each step; its
    /// other results (accelerations, constraint forces) feed nothing it reads, and the next
    /// `mj_step` computes them again from the same state, so the steps that follow are the same.
    pub(super) fn kinematics(&mut self) {
        // SAFETY: model and data belong together.
        unsafe { mj_kinematics(self.data.model().ffi(), self.data.ffi_mut()) };
    }

    /// How often MuJoCo has found the state non-finite or diverging (bad positions, velocities
    /// or accelerations) since the data was made; each time it reset the data and went on.
    pub(super) fn divergences(&self) -> i64 {
        let w = &self.data.ffi().warning;
        [mjtWarning::mjWARN_BADQPOS, mjtWarning::mjWARN_BADQVEL, mjtWarning::mjWARN_BADQACC].iter().map(|&k| i64::from(w[k as usize].number)).sum()
    }

    /// `_reset_hand`: the mocap held at `pos` with the fingers opening, 50 × `frame_skip` steps.
    /// Returns the finger centre afterwards (the episode's `init_tcp`).
    pub(super) fn reset_hand(&mut self, pos: Vec3) -> Vec3 {
        for _ in 0..RESET_HAND_STEPS {
            self.data.mocap_pos_mut()[self.mocap] = pos;
            self.data.mocap_quat_mut()[self.mocap] = MOCAP_QUAT;
            self.simulate(-1.0);
        }
        self.tcp_center()
    }

    /// The centre of the two finger tips (`tcp_center`).
    pub(crate) fn tcp_center(&self) -> Vec3 {
        let s = self.data.site_xpos();
        let (r, l) = (s[self.right_effector], s[self.left_effector]);
        [(r[0] + l[0]) / 2.0, (r[1] + l[1]) / 2.0, (r[2] + l[2]) / 2.0]
    }

    pub(crate) fn body_xpos(&self, id: usize) -> Vec3 {
        self.data.xpos()[id]
    }

    pub(crate) fn site_xpos(&self, id: usize) -> Vec3 {
        self.data.site_xpos()[id]
    }

    pub(crate) fn left_pad(&self) -> Vec3 {
        self.body_xpos(self.left_pad)
    }

    pub(crate) fn right_pad(&self) -> Vec3 {
        self.body_xpos(self.right_pad)
    }

    /// `_set_obj_xyz`: the main object's free joint (qpos 9..12) placed at `pos`, at rest, then a
    /// forward pass (`set_state`).
    pub(crate) fn set_object(&mut self, pos: Vec3) {
        self.data.qpos_mut()[9..12].copy_from_slice(&pos);
        self.data.qvel_mut()[9..15].fill(0.0);
        self.forward();
    }

    pub(crate) fn set_body_pos(&mut self, id: usize, pos: Vec3) {
        // SAFETY: only values change, no size, index or address table.
        unsafe { self.data.model_mut() }.body_pos_mut()[id] = pos;
    }

    pub(crate) fn set_site_pos(&mut self, id: usize, pos: Vec3) {
        // SAFETY: as above.
        unsafe { self.data.model_mut() }.site_pos_mut()[id] = pos;
    }

    /// The 18 values of this moment: hand, finger opening, the task's objects.
    pub(super) fn frame(&self, objects: &[f64; 14]) -> [f64; 18] {
        let mut f = [0.0; 18];
        f[..3].copy_from_slice(&self.body_xpos(self.hand));
        let gap = dist(self.body_xpos(self.right_claw), self.body_xpos(self.left_claw));
        f[3] = (gap / 0.1).clamp(0.0, 1.0);
        f[4..].copy_from_slice(objects);
        f
    }
}
