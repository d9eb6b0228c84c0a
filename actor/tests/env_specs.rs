//! `proto::envs`, the table other processes check data against (e.g. `buffer-server import`),
//! says what the envs the actor makes really have: every hosted id, both observation modes.
use actor::env::{self, Env};
use proto::config::ObsMode;

#[test]
fn the_proto_env_table_matches_every_env_the_actor_makes() {
    let table: Vec<&str> = proto::envs::SPECS.iter().map(|s| s.id).collect();
    assert_eq!(table, env::available(), "proto::envs::SPECS lists the hosted ids, in order");
    for spec in proto::envs::SPECS {
        let proprio: Box<dyn Env> = env::make(spec.id, ObsMode::Proprio).unwrap();
        assert_eq!(proprio.obs_spec(), spec.proprio, "{} proprio", spec.id);
        assert_eq!(proprio.action_spec(), spec.action, "{} action", spec.id);
        let vision = env::make(spec.id, ObsMode::Vision).ok().map(|e| e.obs_spec());
        assert_eq!(vision, spec.vision, "{} vision", spec.id);
    }
}
