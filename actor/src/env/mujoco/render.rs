//! `vision` observations of the MuJoCo envs: 64×64 RGB frames (H×W×C, top row first) of one fixed
//! camera (DMC's [`camera_id`](crate::env::dmc::camera_id), Metaworld's `corner2`), drawn headless
//! through EGL by mujoco-rs's renderer, as dm_control's `physics.render(64, 64, camera_id=…)` draws
//! them: MuJoCo's default visual options with rangefinder rays hidden (dm_control's `MjvOption`), no
//! perturbation, every geom category.
//!
//! An OpenGL context is current on one thread at a time and mujoco-rs's renderer may not leave the
//! thread that made it, while an env must be `Send`. So, as dm_control does with its render
//! executor, each env's renderer lives on a thread of its own, and the env hands it the simulator
//! for the length of one frame and waits for the pixels.
use std::ptr::NonNull;
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::thread::JoinHandle;

use mujoco_rs::prelude::{MjtVisFlag, MjvCamera, MjvOption};
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::{MjData, MjModel};

/// Frame height and width of `vision` observations (DreamerV3's DMC and Metaworld settings).
pub const IMAGE_SIZE: usize = 64;

pub use proto::config::RenderPreset;

/// Sets `preset`'s visual options on `model`; before the renderer is built, which sizes its shadow
/// and multisample buffers from them. `paper` leaves the suite's own settings.
pub(crate) fn apply(preset: RenderPreset, model: &mut MjModel) {
    if preset == RenderPreset::Fast {
        model.vis_mut().quality.shadowsize = 0;
        model.vis_mut().quality.offsamples = 0;
        model.mat_reflectance_mut().fill(0.0);
    }
}

type SimData = MjData<Box<MjModel>>;

/// The simulator, lent to the render thread for one request.
struct Lent(NonNull<SimData>);

// SAFETY: `SimData` is `Send` (the env owning it is); the pointer is used only while the lending
// thread waits for the answer to the request that carried it, so the access is exclusive.
unsafe impl Send for Lent {}

impl Lent {
    /// # Safety
    /// The lender must be waiting for the answer to the request that carried this.
    unsafe fn get(&mut self) -> &mut SimData {
        // SAFETY: see the function's contract.
        unsafe { self.0.as_mut() }
    }
}

/// A frame to draw from the lent simulator into the given buffer (RGB, `IMAGE_SIZE`² × 3).
struct Request {
    data: Lent,
    frame: Vec<u8>,
}

/// The render thread's answer: the request's buffer, drawn into, or back with the reason it is not.
type Answer = Result<Vec<u8>, (Vec<u8>, String)>;

/// A fixed camera of one simulator, drawing on its own GL thread.
pub(crate) struct Camera {
    /// Closed on drop, which ends the thread.
    requests: Option<SyncSender<Request>>,
    frames: Receiver<Answer>,
    thread: Option<JoinHandle<()>>,
}

impl Camera {
    /// Starts the render thread and builds its renderer for `data`'s model (whose visual options
    /// the preset has already set) and camera `camera`.
    pub(crate) fn new(data: &mut SimData, camera: usize) -> Result<Self, String> {
        let ncam = data.model().ncam() as usize;
        if camera >= ncam {
            return Err(format!("the model has {ncam} cameras; camera {camera} does not exist"));
        }
        let (requests, inbox) = mpsc::sync_channel::<Request>(1);
        let (outbox, frames) = mpsc::sync_channel::<Answer>(1);
        let (ready_tx, ready) = mpsc::sync_channel::<Result<(), String>>(1);
        let lent = Lent(NonNull::from(&mut *data));
        let thread = std::thread::Builder::new()
            .name("mujoco-render".into())
            .spawn(move || {
                let mut lent = lent;
                // SAFETY: the constructor waits on `ready` while the renderer is built.
                let model = unsafe { lent.get() }.model();
                let mut renderer = match build_renderer(model, camera) {
                    Ok(r) => {
                        let _ = ready_tx.send(Ok(()));
                        r
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                drop(ready_tx);
                for Request { mut data, mut frame } in inbox {
                    // SAFETY: the requester waits for this request's answer.
                    let data = unsafe { data.get() };
                    let answer = match draw(&mut renderer, data, &mut frame) {
                        Ok(()) => Ok(frame),
                        Err(e) => Err((frame, e)),
                    };
                    if outbox.send(answer).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| format!("could not start the render thread: {e}"))?;
        match ready.recv() {
            Ok(Ok(())) => Ok(Self { requests: Some(requests), frames, thread: Some(thread) }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err("the render thread ended while building its renderer".into())
            }
        }
    }

    /// Draws the current state of `data` (the simulator this camera was built for) into `frame`,
    /// resized to `IMAGE_SIZE`² × 3.
    pub(crate) fn render(&mut self, data: &mut SimData, frame: &mut Vec<u8>) -> Result<(), String> {
        let buffer = std::mem::take(frame);
        let sent = self.requests.as_ref().map(|r| r.send(Request { data: Lent(NonNull::from(&mut *data)), frame: buffer }));
        if !matches!(sent, Some(Ok(()))) {
            return Err("the render thread has ended".into());
        }
        // Blocking here is what keeps `data` lent to the render thread only while it draws.
        match self.frames.recv() {
            Ok(Ok(f)) => {
                *frame = f;
                Ok(())
            }
            Ok(Err((f, e))) => {
                *frame = f;
                Err(e)
            }
            Err(_) => Err("the render thread ended while drawing".into()),
        }
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        // Closing the request channel ends the thread, which frees its GL context itself.
        self.requests = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn build_renderer(model: &MjModel, camera: usize) -> Result<MjRenderer, String> {
    let mut option = MjvOption::default();
    // dm_control's `wrapper.MjvOption` hides rangefinder rays.
    option.flags[MjtVisFlag::mjVIS_RANGEFINDER as usize] = 0;
    MjRenderer::builder()
        .width(IMAGE_SIZE as u32)
        .height(IMAGE_SIZE as u32)
        .num_visual_user_geom(0)
        .camera(MjvCamera::new_fixed(camera))
        .opts(option)
        .build(model)
        .map_err(|e| {
            let cause = std::error::Error::source(&e).map(|s| format!(": {s}")).unwrap_or_default();
            format!(
                "could not open a headless EGL renderer ({e}{cause}); vision needs EGL and Mesa (Debian packages \
                 libegl1 libegl-mesa0 libgl1-mesa-dri, which deploy/bootstrap installs) or a GPU driver's EGL"
            )
        })
}

fn draw(renderer: &mut MjRenderer, data: &mut SimData, frame: &mut Vec<u8>) -> Result<(), String> {
    renderer.sync_data(data).map_err(|e| format!("could not update the scene: {e}"))?;
    renderer.render().map_err(|e| format!("could not render: {e}"))?;
    let rgb = renderer.rgb_flat().ok_or("the renderer has RGB off")?;
    frame.clear();
    frame.extend_from_slice(rgb);
    Ok(())
}
