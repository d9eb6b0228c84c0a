fn main() {
    let m = mujoco_rs::wrappers::MjModel::from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>").unwrap();
    println!("{}", m.ffi().nq);
}
