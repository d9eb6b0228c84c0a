//! The learner: DreamerV3 on tch (`agent`, `nets/`, `behavior`, `expl`, `optim`, `returns`,
//! `checkpoint`), the online side (`leasing`, `batch`, `episodes`), the regimes on one training
//! loop (`regime/`), the evaluation metrics and OOD ratio (`ood`), `bench` and `learner doctor`.
pub mod agent;
pub mod alloc;
pub mod analyze;
pub mod batch;
pub mod behavior;
pub mod bench;
pub mod checkpoint;
pub mod episodes;
pub mod expl;
pub mod imagination;
pub mod leasing;
pub mod nets;
pub mod ood;
pub mod optim;
pub mod preset;
pub mod regime;
pub mod returns;
pub mod run;
#[cfg(test)]
mod testing;

use serde::Serialize;
use tch::{Device, Kind, Tensor};

/// What `learner doctor` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Doctor {
    /// Whether this binary was built with the `cuda` feature.
    pub cuda_feature: bool,
    pub cuda_available: bool,
    pub cuda_devices: i64,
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
    #[error("device {0:?} is not valid: use cpu, cuda or cuda:N")]
    BadDevice(String),
    #[error("device {device} was asked for, but libtorch sees no CUDA device (cuda feature: {feature}); build with --features cuda after deploy/bootstrap --cuda, on a machine with a GPU")]
    NoCuda { device: String, feature: bool },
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

/// Runs a small matrix product on `device` and checks it against the hand-computed result.
pub fn doctor(device: &str) -> Result<Doctor, DoctorError> {
    let dev = parse_device(device)?;
    if dev != Device::Cpu && !tch::Cuda::is_available() {
        return Err(DoctorError::NoCuda { device: device.to_owned(), feature: cfg!(feature = "cuda") });
    }
    let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2]).to_device(dev);
    let b = Tensor::from_slice(&[5.0f32, 6.0, 7.0, 8.0]).view([2, 2]).to_device(dev);
    let c = a.f_matmul(&b)?.to_device(Device::Cpu).to_kind(Kind::Float).reshape([-1]);
    let matmul: Vec<f32> = Vec::<f32>::try_from(&c)?;
    Ok(Doctor {
        cuda_feature: cfg!(feature = "cuda"),
        cuda_available: tch::Cuda::is_available(),
        cuda_devices: tch::Cuda::device_count(),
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
        assert!(matches!(parse_device("gpu"), Err(DoctorError::BadDevice(_))));
    }
}
