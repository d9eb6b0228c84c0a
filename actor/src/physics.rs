//! MuJoCo through mujoco-rs. For now: the version and a self-check the test suite and `actor doctor`
//! run, proving that libmujoco loads and steps; the DMC tasks build on it.
use mujoco_rs::wrappers::MjModel;

/// The MuJoCo library version this process loaded, e.g. "3.17.0".
pub fn mujoco_version() -> String {
    // SAFETY: mj_versionString returns a pointer to a static NUL-terminated string.
    unsafe { std::ffi::CStr::from_ptr(mujoco_rs::mujoco_c::mj_versionString()) }.to_string_lossy().into_owned()
}

/// Drops a free body for `steps` steps of `timestep` seconds with gravity 9.81 and no contact, and
/// returns how far it fell. MuJoCo's semi-implicit Euler gives v_k = -g·k·dt and
/// z_n = z_0 - g·dt²·n(n+1)/2, which [`expected_free_fall`] computes by hand.
pub fn free_fall(steps: usize, timestep: f64) -> Result<f64, String> {
    let xml = format!(
        "<mujoco><option timestep='{timestep}' gravity='0 0 -9.81' integrator='Euler'/>\
         <worldbody><body pos='0 0 10'><freejoint/><geom type='sphere' size='0.1' contype='0' conaffinity='0'/></body></worldbody></mujoco>"
    );
    let model = MjModel::from_xml_string(&xml).map_err(|e| format!("MuJoCo could not load the free-fall model: {e:?}"))?;
    let mut data = model.make_data();
    let z0 = data.qpos()[2];
    for _ in 0..steps {
        data.step();
    }
    Ok(z0 - data.qpos()[2])
}

/// The hand-derived fall distance of [`free_fall`].
pub fn expected_free_fall(steps: usize, timestep: f64) -> f64 {
    let n = steps as f64;
    9.81 * timestep * timestep * n * (n + 1.0) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loaded_mujoco_is_version_3_17_0() {
        assert_eq!(mujoco_version(), "3.17.0");
    }

    #[test]
    fn a_free_body_falls_as_semi_implicit_euler_predicts() {
        let fell = free_fall(100, 0.002).unwrap();
        // 9.81 · 0.002² · 100·101/2 = 0.198162
        assert!((fell - 0.198162).abs() < 1e-9, "fell {fell}");
        assert!((fell - expected_free_fall(100, 0.002)).abs() < 1e-12);
    }
}
