//! `metaworld/<task>`: the paper's eight Metaworld manipulation tasks on MuJoCo, faithful to the
//! `metaworld` 3.1.1 package (its v3 envs, default `v2` reward functions), in the single-task
//! setting the DreamerV3-family Metaworld wrapper uses.
//!
//! The Sawyer arm and the tasks' objects come from the installed package's XML assets
//! (`metaworld/assets/sawyer_xyz/*.xml`, read at run time, see [`assets_dir`]); none is copied
//! here. The package pins MuJoCo 3.3.0; bootstrap installs it without its dependencies beside our
//! 3.17, where a weld's `eq_data` has 12 entries instead of the 11 the package writes (see
//! [`WELD_DATA`]).
//!
//! What every task shares (`metaworld/sawyer_xyz_env.py`, gymnasium's `MujocoEnv`):
//! - **Control**: the hand follows a mocap body welded to it. An action is 4 values: the first
//!   three, clipped to [−1, 1] and scaled by 1/100, move the mocap (clipped to the task's hand
//!   box; its quaternion is set to (1, 0, 1, 0) each step); the fourth drives the two finger
//!   actuators as (a, −a) (MuJoCo clamps them to their control range). Then `frame_skip` = 5
//!   `mj_step`s and the package's `mj_forward` (of which we run the kinematics only, see
//!   `Arm::kinematics`), after which the observation and reward are read.
//! - **Episode**: the package truncates at 500 env steps. As in the DreamerV3 wrapper, one agent
//!   step repeats its action for [`ACTION_REPEAT`] env steps, sums their rewards and reports
//!   success if either step succeeded: 250 agent steps, `is_last` at the end, never `is_terminal`.
//! - **Start**: every reset draws the task's random vector anew (object and goal positions, the
//!   wrapper's `_freeze_rand_vec = False`). As the package does, a reset runs the task's
//!   `reset_model` twice: once from the state the last episode left, then after `mj_resetData`.
//!   Each `reset_model` first holds the mocap at the task's hand start for 50 × 5 steps
//!   (`_reset_hand`); the first one's are skipped, since `mj_resetData` wipes what they do
//!   (`MetaworldEnv::start`).
//! - **Observation** (39 values, goal observable as in `MT1`): hand position (3), finger opening
//!   (1), the task's object positions and quaternions padded to 14, the same 18 of the previous
//!   env step, and the goal (3). After a step (not at reset) the hand and finger values are clipped
//!   to the package's hand space and the goal to the task's goal space.
//! - **Success** comes with each step: [`Env::success`].
//! - **Failure**: where MuJoCo finds the state diverged (and resets it), the step's observation
//!   and reward are NaN, so that the actor ends the episode as an env failure (`env_step`).
//!
//! Random numbers are our own stream; the distributions are the package's (numpy's global
//! `np.random.uniform`, as the wrapper leaves it).
use std::path::{Path, PathBuf};
use std::time::Instant;

use mujoco_rs::mujoco_c::mj_resetData;
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use mujoco_rs::wrappers::MjData;
use proto::config::{ObsMode, RenderPreset};

use super::mujoco::render::{self, Camera, IMAGE_SIZE};
use super::mujoco::{route_mujoco_log, Rng, Simulated};
use super::{Env, EnvError};

mod arm;
pub mod replay;
mod rewards;
mod tasks;

pub(crate) use arm::Arm;

/// Env ids of this family.
pub const IDS: &[&str] = &[
    "metaworld/assembly",
    "metaworld/basketball",
    "metaworld/button-press",
    "metaworld/lever-pull",
    "metaworld/peg-insert-side",
    "metaworld/pick-place",
    "metaworld/soccer",
    "metaworld/window-open",
];

/// MuJoCo steps per env step (the package's `frame_skip`).
pub const FRAME_SKIP: usize = 5;

/// Env steps per agent step (the DreamerV3 wrapper's action repeat, the paper's App. A).
pub const ACTION_REPEAT: u32 = 2;

/// Env steps per episode (the package's `max_path_length`).
pub const MAX_PATH_LENGTH: u32 = 500;

/// Observation length: 18 of this step, 18 of the last, the goal.
pub const OBS_DIM: usize = 39;

/// Each weld's `eq_data`: what the package writes (`reset_mocap_welds`: anchor 0, relative pose
/// with position 0 and quaternion (−1, 0, 0, 0), torque scale 5), in MuJoCo 3.17's layout, whose
/// 12th entry flags a relative pose the compiler computed itself: 0, since this one is given.
/// The package writes 11 values (the older layout) and fails on 3.17; its reference runs here
/// write these.
pub const WELD_DATA: [f64; 12] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0, 0.0];

/// Environment variable naming the installed `metaworld` package folder (the one holding
/// `assets/`); overrides the search next to the executable.
pub const METAWORLD_ENV: &str = "TANDEM_METAWORLD";

/// The package's `_HAND_SPACE`: where observed hand positions are clipped.
const HAND_SPACE: ([f64; 3], [f64; 3]) = ([-0.525, 0.348, -0.0525], [0.525, 1.025, 0.7]);
/// Mocap displacement per unit of action.
const ACTION_SCALE: f64 = 1.0 / 100.0;
/// The camera the DreamerV3-family wrappers render, and the position they give it.
const CAMERA: &str = "corner2";
const CAMERA_POS: [f64; 3] = [0.75, 0.075, 0.7];

/// The installed metaworld's `assets/` folder: `$TANDEM_METAWORLD/assets`, else
/// `<repo>/.deps/metaworld/assets` found from the executable, else from this crate's folder.
pub fn assets_dir() -> Result<PathBuf, String> {
    let probe = "sawyer_xyz/sawyer_pick_place_v3.xml";
    if let Some(root) = std::env::var_os(METAWORLD_ENV) {
        let dir = PathBuf::from(root).join("assets");
        if dir.join(probe).is_file() {
            return Ok(dir);
        }
        return Err(format!(
            "{METAWORLD_ENV} is set, but {} holds no metaworld assets ({probe}); point it at the metaworld package \
             folder, or unset it and run deploy/bootstrap",
            dir.display()
        ));
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).take(4).map(Path::to_path_buf));
    }
    roots.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    let mut tried = Vec::new();
    for root in roots {
        let dir = root.join(".deps/metaworld/assets");
        if dir.join(probe).is_file() {
            return Ok(dir);
        }
        tried.push(dir.display().to_string());
    }
    Err(format!(
        "no metaworld assets found (looked in {}); run deploy/bootstrap, or set {METAWORLD_ENV} to the metaworld \
         package folder",
        tried.join(", ")
    ))
}

fn build_error(name: &str, reason: impl std::fmt::Display) -> EnvError {
    EnvError::Build { id: format!("metaworld/{name}"), reason: reason.to_string() }
}

/// Makes `metaworld/<name>`; `None` if this family has no such task.
pub fn make_with(name: &str, obs: ObsMode, preset: RenderPreset) -> Option<Result<Box<dyn Env>, EnvError>> {
    tasks::make(name)?;
    Some(MetaworldEnv::new(name, obs, preset).map(|e| Box::new(e) as Box<dyn Env>))
}

pub(crate) type Vec3 = [f64; 3];

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub(crate) fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

pub(crate) fn dist(a: Vec3, b: Vec3) -> f64 {
    norm(&sub(a, b))
}

/// What a task's reward reads of its episode start.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Episode {
    pub(crate) obj_init_pos: Vec3,
    pub(crate) target_pos: Vec3,
    pub(crate) init_tcp: Vec3,
    /// A task's own constant ([`Task::extra`] names it), else zeros.
    pub(crate) extra: Vec3,
}

/// A task's fixed numbers (its constructor's in the package).
pub(crate) struct Spec {
    pub(crate) xml: &'static str,
    pub(crate) hand_low: Vec3,
    pub(crate) hand_high: Vec3,
    pub(crate) hand_init_pos: Vec3,
    /// `_random_reset_space`.
    pub(crate) random_low: &'static [f64],
    pub(crate) random_high: &'static [f64],
    /// `goal_space`: where the observed goal is clipped.
    pub(crate) goal_low: Vec3,
    pub(crate) goal_high: Vec3,
}

/// A model field a task sets per episode, addressed by element name (replay's `task` object).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Field {
    BodyPos,
    SitePos,
}

impl Field {
    pub(crate) fn key(self) -> &'static str {
        match self {
            Field::BodyPos => "body_pos",
            Field::SitePos => "site_pos",
        }
    }

    fn object(self) -> MjtObjBase {
        match self {
            Field::BodyPos => MjtObjBase::mjOBJ_BODY,
            Field::SitePos => MjtObjBase::mjOBJ_SITE,
        }
    }
}

/// A reward and whether the step succeeded.
pub(crate) struct Evaluation {
    pub(crate) reward: f64,
    pub(crate) success: bool,
}

/// One Metaworld task on the arm.
pub(crate) trait Task: Send {
    fn spec(&self) -> &'static Spec;
    /// Finds the task's elements in the loaded model.
    fn bind(&mut self, arm: &Arm) -> Result<(), String>;
    /// `reset_model` after `_reset_hand`: draws the random vector, places objects and goal,
    /// fills `episode` (its `init_tcp` is set already).
    fn reset_model(&mut self, arm: &mut Arm, episode: &mut Episode, draw: &mut dyn FnMut() -> Vec<f64>);
    /// The object positions and quaternions (`_get_pos_objects`, `_get_quat_objects`), padded.
    fn objects(&self, arm: &Arm, out: &mut [f64; 14]);
    /// The goal as observed now (`_get_pos_goal`).
    fn goal(&self, _arm: &Arm, episode: &Episode) -> Vec3 {
        episode.target_pos
    }
    /// `evaluate_state` with the `v2` reward.
    fn evaluate(&self, arm: &Arm, episode: &Episode, obs: &[f64; OBS_DIM], action: &[f64]) -> Evaluation;
    /// The model fields `reset_model` sets.
    fn fields(&self) -> &'static [(Field, &'static str)];
    /// The name of `Episode::extra` in a start state, if the task has one, and how many values.
    fn extra(&self) -> Option<(&'static str, usize)> {
        None
    }
}

/// A Metaworld task as a tandem env.
pub struct MetaworldEnv {
    name: String,
    arm: Arm,
    task: Box<dyn Task>,
    episode: Episode,
    rng: Rng,
    /// Env steps per agent step.
    repeat: u32,
    /// Env steps taken in this episode (`curr_path_length`).
    path_length: u32,
    /// The last frame (`_prev_obs`).
    prev: [f64; 18],
    obs: [f64; OBS_DIM],
    /// Whether the last agent step succeeded.
    success: bool,
    camera: Option<Camera>,
    frame: Vec<u8>,
}

impl MetaworldEnv {
    /// `metaworld/<name>` with observations `obs`; `vision` frames from the `corner2` camera
    /// drawn with `preset`.
    pub fn new(name: &str, obs: ObsMode, preset: RenderPreset) -> Result<Self, EnvError> {
        Self::with_repeat(name, ACTION_REPEAT, obs, preset)
    }

    /// As [`MetaworldEnv::new`] with `repeat` env steps per agent step.
    pub fn with_repeat(name: &str, repeat: u32, obs: ObsMode, preset: RenderPreset) -> Result<Self, EnvError> {
        route_mujoco_log();
        let unknown = || EnvError::Unknown { id: format!("metaworld/{name}"), available: IDS.join(", ") };
        let mut task = tasks::make(name).ok_or_else(unknown)?;
        let assets = assets_dir().map_err(|e| build_error(name, e))?;
        let spec = task.spec();
        let mut arm = Arm::load(&assets.join("sawyer_xyz").join(spec.xml), spec.hand_low, spec.hand_high).map_err(|e| build_error(name, e))?;
        task.bind(&arm).map_err(|e| build_error(name, e))?;
        let camera = match obs {
            ObsMode::Proprio => None,
            ObsMode::Vision => {
                let cam = arm.id(MjtObjBase::mjOBJ_CAMERA, CAMERA).map_err(|e| build_error(name, e))?;
                // SAFETY: only values change, no size, index or address table.
                let model = unsafe { arm.data.model_mut() };
                model.cam_pos_mut()[cam] = CAMERA_POS;
                render::apply(preset, model);
                Some(Camera::new(&mut arm.data, cam).map_err(|e| build_error(name, e))?)
            }
        };
        let mut env = Self {
            name: name.to_owned(),
            arm,
            task,
            episode: Episode::default(),
            rng: Rng::new(0),
            repeat: repeat.max(1),
            path_length: 0,
            prev: [0.0; 18],
            obs: [0.0; OBS_DIM],
            success: false,
            camera,
            frame: vec![0; IMAGE_SIZE * IMAGE_SIZE * 3],
        };
        env.start(0);
        Ok(env)
    }

    fn current_frame(&self) -> [f64; 18] {
        let mut objects = [0.0; 14];
        self.task.objects(&self.arm, &mut objects);
        self.arm.frame(&objects)
    }

    /// `_get_obs`: this frame, the last, the goal; this frame becomes the last.
    fn observe(&mut self) -> [f64; OBS_DIM] {
        let now = self.current_frame();
        let mut obs = [0.0; OBS_DIM];
        obs[..18].copy_from_slice(&now);
        obs[18..36].copy_from_slice(&self.prev);
        obs[36..].copy_from_slice(&self.task.goal(&self.arm, &self.episode));
        self.prev = now;
        obs
    }

    /// `reset_model`: the hand to its start (unless `settle` is false), then the task's placement.
    fn reset_model(&mut self, settle: bool) {
        let spec = self.task.spec();
        if settle {
            self.episode.init_tcp = self.arm.reset_hand(spec.hand_init_pos);
        }
        let rng = &mut self.rng;
        let mut draw = || spec.random_low.iter().zip(spec.random_high).map(|(&lo, &hi)| rng.uniform(lo, hi)).collect::<Vec<f64>>();
        self.task.reset_model(&mut self.arm, &mut self.episode, &mut draw);
    }

    /// The package's `reset`: `reset_model` from where the last episode ended (its hand's
    /// settling only if `settle_first`), `mj_resetData`, `reset_model` again; the observation
    /// with this frame as the last.
    fn start_settling_first(&mut self, seed: u64, settle_first: bool) {
        self.rng = Rng::new(seed);
        self.reset_model(settle_first);
        // SAFETY: model and data belong together; mj_resetData only writes into the data.
        unsafe { mj_resetData(self.arm.data.model().ffi(), self.arm.data.ffi_mut()) };
        self.reset_model(true);
        // The package's `reset`: this frame is also the last.
        let mut obs = self.observe();
        obs.copy_within(..18, 18);
        self.obs = obs;
        self.path_length = 0;
        self.success = false;
        self.render();
    }

    /// One env step (the package's `step`): the observation clipped, its reward and success.
    /// Physics that went non-finite ends the episode as an env failure: MuJoCo resets its data
    /// and warns (the package then steps on from MuJoCo's reset), we return a non-finite
    /// observation and reward, which the actor turns into an `ENV_FAILURE` step that ends the
    /// episode, as for DMC.
    fn env_step(&mut self, action: &[f64]) -> Evaluation {
        let divergences = self.arm.divergences();
        self.arm.move_mocap(&action[..3]);
        self.arm.simulate(action[3]);
        if self.arm.divergences() > divergences {
            self.obs = [f64::NAN; OBS_DIM];
            self.path_length += 1;
            return Evaluation { reward: f64::NAN, success: false };
        }
        self.path_length += 1;
        self.arm.kinematics();
        let mut obs = self.observe();
        let spec = self.task.spec();
        for base in [0, 18] {
            for k in 0..3 {
                obs[base + k] = obs[base + k].clamp(HAND_SPACE.0[k], HAND_SPACE.1[k]);
            }
            obs[base + 3] = obs[base + 3].clamp(-1.0, 1.0);
        }
        for k in 0..3 {
            obs[36 + k] = obs[36 + k].clamp(spec.goal_low[k], spec.goal_high[k]);
        }
        self.obs = obs;
        self.task.evaluate(&self.arm, &self.episode, &self.obs, action)
    }

    /// One agent step in f64: `repeat` env steps with `action` (4 values), the summed reward and
    /// whether the episode's 500 env steps are done. [`MetaworldEnv::success`] tells whether
    /// either env step succeeded.
    pub fn step_f64(&mut self, action: &[f64]) -> (f64, bool) {
        let mut reward = 0.0;
        self.success = false;
        let mut last = false;
        for _ in 0..self.repeat {
            let e = self.env_step(action);
            reward += e.reward;
            self.success |= e.success;
            // A failed step (NaN) ends the episode; the repeat does not step on from MuJoCo's reset.
            if self.path_length >= MAX_PATH_LENGTH || reward.is_nan() {
                last = true;
                break;
            }
        }
        self.render();
        (reward, last)
    }

    /// Whether the last agent step succeeded (`info["success"]` of either env step).
    pub fn succeeded(&self) -> bool {
        self.success
    }

    /// The current observation in f64 (the env hands it out as f32).
    pub fn observation_f64(&self) -> &[f64; OBS_DIM] {
        &self.obs
    }

    /// `vision`: the current frame; `None` under `proprio`.
    pub fn frame(&self) -> Option<&[u8]> {
        self.camera.as_ref().map(|_| self.frame.as_slice())
    }

    fn render(&mut self) {
        if let Some(camera) = &mut self.camera {
            if let Err(e) = camera.render(&mut self.arm.data, &mut self.frame) {
                tracing::error!(env = %format!("metaworld/{}", self.name), "vision frame lost: {e}");
                self.frame.clear();
                self.frame.resize(IMAGE_SIZE * IMAGE_SIZE * 3, 0);
            }
        }
    }

    /// Puts the env into `start` (an `actor replay` state: physics, mocap, the task's model fields
    /// and episode constants, the last frame), as if a reset had produced it.
    pub fn set_start(&mut self, start: &replay::StartState) -> Result<(), String> {
        replay::apply(self, start)
    }

    fn agent_action(action: &[f32]) -> [f64; 4] {
        let mut a = [0.0; 4];
        a.iter_mut().zip(action).for_each(|(a, &x)| *a = x as f64);
        a
    }
}

impl Simulated for MetaworldEnv {
    type Start = replay::StartState;

    fn action_dim(&self) -> usize {
        4
    }

    fn observation(&self) -> &[f64] {
        &self.obs
    }

    fn image(&self) -> Option<&[u8]> {
        self.frame()
    }

    /// Of the first `reset_model` only its draws and model fields outlive `mj_resetData` (and its
    /// model fields depend on its draws alone), so its 250 settling steps are skipped: a twelfth
    /// of an episode's physics, with the same start bit for bit (`the_first_reset_model_s_settling_changes_nothing`).
    fn start(&mut self, seed: u64) {
        self.start_settling_first(seed, false);
    }

    fn start_at(&mut self, seed: u64, start: &replay::StartState) -> Result<(), String> {
        self.rng = Rng::new(seed);
        self.set_start(start)
    }

    fn act(&mut self, action: &[f32]) -> (f64, bool) {
        self.step_f64(&Self::agent_action(action))
    }

    fn task_success(&self) -> Option<bool> {
        Some(self.success)
    }

    fn physics_steps(&self) -> u64 {
        self.arm.physics_steps
    }

    fn physics_steps_per_agent_step(&self) -> u32 {
        self.repeat * FRAME_SKIP as u32
    }

    /// `mj_step` on a second data of the same model from the env's current state, with a new
    /// uniform random gripper control and mocap target move every `frame_skip` steps, as the
    /// random policy `actor bench` uses drives them.
    fn bare_physics_rate(&mut self, steps: usize) -> f64 {
        let model = self.arm.model();
        let mut data = MjData::new(model);
        data.qpos_mut().copy_from_slice(self.arm.data.qpos());
        data.qvel_mut().copy_from_slice(self.arm.data.qvel());
        data.mocap_pos_mut().copy_from_slice(self.arm.data.mocap_pos());
        data.mocap_quat_mut().copy_from_slice(self.arm.data.mocap_quat());
        let mut rng = Rng::new(1);
        let mocap = self.arm.mocap;
        let start = Instant::now();
        for i in 0..steps {
            if i % FRAME_SKIP == 0 {
                let grip = rng.uniform(-1.0, 1.0);
                data.ctrl_mut().copy_from_slice(&[grip, -grip]);
                for (k, p) in data.mocap_pos_mut()[mocap].iter_mut().enumerate() {
                    *p = (*p + rng.uniform(-1.0, 1.0) * ACTION_SCALE).clamp(self.arm.mocap_low[k], self.arm.mocap_high[k]);
                }
            }
            data.step();
        }
        steps as f64 / start.elapsed().as_secs_f64().max(1e-9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(name: &str) -> MetaworldEnv {
        MetaworldEnv::new(name, ObsMode::Proprio, RenderPreset::Fast).unwrap()
    }

    #[test]
    fn the_first_reset_model_s_settling_changes_nothing() {
        // Resets from the end of an episode and from mid-episode, with and without the first
        // `reset_model`'s 250 settling steps: the same start, bit for bit, then the same steps.
        for id in IDS {
            let task = id.strip_prefix("metaworld/").unwrap();
            let (mut full, mut skipped) = (env(task), env(task));
            for (round, seed) in [11u64, 12, 13].into_iter().enumerate() {
                full.start_settling_first(seed, true);
                skipped.start_settling_first(seed, false);
                assert_eq!(full.observation_f64(), skipped.observation_f64(), "{id} seed {seed}: reset observation");
                assert_eq!(full.arm.data.qpos(), skipped.arm.data.qpos(), "{id} seed {seed}: qpos");
                assert_eq!(full.arm.data.qacc_warmstart(), skipped.arm.data.qacc_warmstart(), "{id} seed {seed}");
                assert_eq!(full.episode, skipped.episode, "{id} seed {seed}: episode constants");
                for t in 0..(40 + 100 * round) {
                    let a = [(t as f64 * 0.7).sin(), (t as f64 * 0.3).cos(), 0.5 - (t % 3) as f64 * 0.5, 1.0 - (t % 2) as f64 * 2.0];
                    let (rf, _) = full.step_f64(&a);
                    let (rs, _) = skipped.step_f64(&a);
                    assert_eq!((rf.to_bits(), full.observation_f64()), (rs.to_bits(), skipped.observation_f64()), "{id} seed {seed} t={t}");
                }
            }
        }
    }

    #[test]
    fn an_unknown_task_lists_the_eight() {
        let err = crate::env::make("metaworld/pick-place-v3", ObsMode::Proprio).err().expect("no such task");
        let text = err.to_string();
        assert!(text.contains("metaworld/pick-place-v3"), "{text}");
        for id in IDS {
            assert!(text.contains(id), "{text} lacks {id}");
        }
    }

    #[test]
    fn actions_outside_the_box_act_as_the_package_clips_them() {
        // xyz clipped to [-1, 1] before scaling; the gripper by MuJoCo's control range, and the
        // rewards clamp it themselves: the same steps, bit for bit.
        let (mut a, mut b) = (env("pick-place"), env("pick-place"));
        a.start(3);
        b.start(3);
        for t in 0..40 {
            let s = if t % 2 == 0 { 1.0 } else { -1.0 };
            let (ra, _) = a.step_f64(&[3.0 * s, -1.7 * s, 1.3, 5.0 * s]);
            let (rb, _) = b.step_f64(&[s, -s, 1.0, s]);
            assert_eq!(ra.to_bits(), rb.to_bits(), "t={t}");
            assert_eq!(a.observation_f64(), b.observation_f64(), "t={t}");
        }
    }

    #[test]
    fn non_finite_physics_ends_the_episode_with_a_non_finite_step_and_the_next_reset_is_clean() {
        let mut env = env("soccer");
        let mut scratch = Vec::new();
        env.reset_into(1, &mut scratch);
        let (info, obs) = env.step_into(&[f32::NAN, 0.0, 0.0, 0.0], &mut scratch);
        assert!(info.reward.is_nan() && info.is_last, "{info:?}");
        assert!(obs.chunks_exact(4).any(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_nan()));
        let (info, obs) = env.reset_into(2, &mut scratch);
        assert!(info.is_first && obs.chunks_exact(4).all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()));
        let (info, _) = env.step_into(&[0.1, 0.0, 0.0, 0.0], &mut scratch);
        assert!(info.reward.is_finite() && !info.is_last);
    }

    #[test]
    fn an_episode_is_250_agent_steps_and_truncated_not_terminal() {
        let mut env = env("button-press");
        let mut scratch = Vec::new();
        env.reset_into(0, &mut scratch);
        let mut steps = 0;
        loop {
            let (info, _) = env.step_into(&[0.0, 0.5, 0.0, 0.0], &mut scratch);
            steps += 1;
            assert_eq!(info.discount, 1.0);
            assert!(!info.is_terminal);
            if info.is_last {
                break;
            }
        }
        assert_eq!(steps, MAX_PATH_LENGTH / ACTION_REPEAT);
    }
}
