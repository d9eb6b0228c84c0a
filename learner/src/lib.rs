//! The learner: DreamerV3 on tch (`agent`, `nets/`, `behavior`, `expl`, `optim`, `returns`,
//! `checkpoint`), the online side (`leasing`, `batch`, `episodes`, acting in `lockstep`), the
//! regimes on one training loop (`regime/`), a learner's folder (`folder`), the Active's world
//! model stream to its Tandem_sameWM twins (`wm_stream`), the evaluation metrics and OOD ratio
//! (`ood`), `bench` and `learner doctor`.
pub mod agent;
pub mod alloc;
pub mod analyze;
pub mod batch;
pub mod behavior;
pub mod bench;
pub mod checkpoint;
pub mod episodes;
pub mod expl;
pub mod folder;
pub mod imagination;
pub mod leasing;
pub mod lockstep;
pub mod nets;
pub mod ood;
pub mod optim;
pub mod preset;
pub mod regime;
pub mod returns;
pub mod run;
#[cfg(test)]
mod testing;
pub mod wm_stream;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

/// What `learner doctor` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Doctor {
    /// Whether this binary was built with the `cuda` feature.
    pub cuda_feature: bool,
    pub cuda_available: bool,
    pub cuda_devices: i64,
    /// Why no CUDA device is visible (build feature, driver or library); `None` when one is.
    pub cuda_missing: Option<String>,
    /// The device the check ran on.
    pub device: String,
    pub threads: i32,
    /// `[[1,2],[3,4]] · [[5,6],[7,8]]` computed by libtorch; by hand it is `[[19,22],[43,50]]`.
    pub matmul: Vec<f32>,
    pub ok: bool,
}

/// Why the self-check could not run.
#[derive(Debug, thiserror::Error)]
pub enum DoctorError {
    #[error("device {0:?} is not valid: use cpu, cuda or cuda:N (N a GPU index, from 0)")]
    BadDevice(String),
    #[error("device {device} was asked for, but no CUDA device is visible: {why}; or run on the CPU (learner.device = \"cpu\")")]
    NoCuda { device: String, why: String },
    #[error("device {device} was asked for, but this machine has {count} CUDA device(s): use cuda:0 to cuda:{}", count - 1)]
    NoSuchGpu { device: String, count: i64 },
    #[error("libtorch failed: {0}")]
    Torch(#[from] tch::TchError),
}

/// Parses `cpu`, `cuda` or `cuda:N`.
pub fn parse_device(s: &str) -> Result<Device, DoctorError> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::Cuda(0)),
        _ => s.strip_prefix("cuda:").and_then(|n| n.parse().ok()).map(Device::Cuda).ok_or_else(|| DoctorError::BadDevice(s.to_owned())),
    }
}

/// Why no CUDA device is visible to libtorch, or `None` when one is: the build feature, the
/// driver, or the CUDA libraries.
pub fn cuda_missing() -> Option<String> {
    if tch::Cuda::is_available() {
        return None;
    }
    Some(if !cfg!(feature = "cuda") {
        "this learner was built without the cuda feature (a CPU libtorch): run deploy/bootstrap --cuda, then cargo build --release --features cuda".to_owned()
    } else if !std::path::Path::new("/proc/driver/nvidia/version").exists() {
        "no NVIDIA driver is loaded (no /proc/driver/nvidia/version): this machine has no GPU, or its driver is not installed".to_owned()
    } else {
        "the NVIDIA driver is loaded but libtorch found no device: its CUDA libraries did not load (check LD_LIBRARY_PATH holds torch/lib and the nvidia-* libraries), or CUDA_VISIBLE_DEVICES hides the GPUs".to_owned()
    })
}

/// The device `s` names, checked to be usable here: a learner asked for a GPU it cannot have
/// stops before it connects to anything or writes anything.
pub fn check_device(s: &str) -> Result<Device, DoctorError> {
    let device = parse_device(s)?;
    if let Device::Cuda(i) = device {
        if let Some(why) = cuda_missing() {
            return Err(DoctorError::NoCuda { device: s.to_owned(), why });
        }
        let count = tch::Cuda::device_count();
        if i as i64 >= count {
            return Err(DoctorError::NoSuchGpu { device: s.to_owned(), count });
        }
    }
    Ok(device)
}

/// Runs a small matrix product on `device` and checks it against the hand-computed result.
pub fn doctor(device: &str) -> Result<Doctor, DoctorError> {
    let dev = check_device(device)?;
    let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2]).to_device(dev);
    let b = Tensor::from_slice(&[5.0f32, 6.0, 7.0, 8.0]).view([2, 2]).to_device(dev);
    let c = a.f_matmul(&b)?.to_device(Device::Cpu).to_kind(Kind::Float).reshape([-1]);
    let matmul: Vec<f32> = Vec::<f32>::try_from(&c)?;
    Ok(Doctor {
        cuda_feature: cfg!(feature = "cuda"),
        cuda_available: tch::Cuda::is_available(),
        cuda_devices: tch::Cuda::device_count(),
        cuda_missing: cuda_missing(),
        device: device.to_owned(),
        threads: tch::get_num_threads(),
        ok: matmul == [19.0, 22.0, 43.0, 50.0],
        matmul,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libtorch_multiplies_two_matrices_as_by_hand_on_cpu() {
        let d = doctor("cpu").unwrap();
        assert_eq!(d.matmul, vec![19.0, 22.0, 43.0, 50.0]);
        assert!(d.ok);
    }

    #[test]
    fn device_names_parse_and_bad_ones_are_rejected() {
        assert_eq!(parse_device("cuda:1").unwrap(), Device::Cuda(1));
        for bad in ["gpu", "cudA", "cuda:", "cuda:x", "CPU"] {
            let err = parse_device(bad).unwrap_err();
            assert!(matches!(err, DoctorError::BadDevice(_)) && err.to_string().contains(&format!("{bad:?}")), "{bad}: {err}");
        }
    }

    #[test]
    fn a_gpu_this_machine_cannot_give_is_refused_saying_why() {
        assert_eq!(check_device("cpu").unwrap(), Device::Cpu);
        let count = tch::Cuda::device_count();
        match cuda_missing() {
            // No GPU here (the CI machines): every CUDA device is refused with the reason.
            Some(why) => {
                for dev in ["cuda", "cuda:0", "cuda:7"] {
                    let err = check_device(dev).unwrap_err().to_string();
                    assert!(err.contains(dev) && err.contains(&why) && err.contains("learner.device = \"cpu\""), "{err}");
                }
                assert!(!cfg!(feature = "cuda") || why.contains("driver"), "{why}");
                assert_eq!(doctor("cpu").unwrap().cuda_missing, Some(why));
            }
            None => {
                let beyond = format!("cuda:{count}");
                let err = check_device(&beyond).unwrap_err().to_string();
                assert!(err.contains(&beyond) && err.contains(&format!("has {count} CUDA device")), "{err}");
            }
        }
    }
}
