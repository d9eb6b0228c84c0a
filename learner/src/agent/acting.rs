//! The batched policy call: [`Agent::initial_state`] and [`Agent::policy`] for `K` slots at once
//! (the **Acting** paragraph of the `agent` module header).
use tch::{Device, Kind, Tensor};

use super::{check, reseed, rng_lock, shape_err, Agent, AgentError, Behaviors, PolicyMode, PolicyState, STREAM_POLICY};
use crate::behavior::Dist;
use crate::nets::{ActSpace, RssmState};

impl Agent {
    /// The recurrent state of `slots` fresh slots: zero latents and zero previous actions.
    pub fn initial_state(&self, slots: usize) -> PolicyState {
        let k = slots as i64;
        PolicyState { latent: self.wm.rssm.initial(k), prev_action: Tensor::zeros([k, self.cfg.act.dim()], (Kind::Float, self.cfg.device)) }
    }

    /// One policy call for `K` slots at once: the current observations (`image [K, H, W, C]` u8
    /// and/or `vector [K, D]` f32, any device) and `is_first [K]` (which resets that slot's
    /// latent and previous action to zero first). Returns the env actions `[K, A']` f32 on CPU:
    /// the index (`A' = 1`) when discrete, the sample clipped to `[−1, 1]` when continuous.
    /// `state` moves on to the posterior after these observations and the chosen actions.
    pub fn policy(
        &mut self,
        image: Option<&Tensor>,
        vector: Option<&Tensor>,
        is_first: &[bool],
        state: &mut PolicyState,
        mode: PolicyMode,
    ) -> Result<Tensor, AgentError> {
        self.act(image, vector, is_first, state, mode).map(|(action, _)| action)
    }

    /// [`Agent::policy`], also returning the action distribution it sampled from.
    pub(crate) fn act(
        &mut self,
        image: Option<&Tensor>,
        vector: Option<&Tensor>,
        is_first: &[bool],
        state: &mut PolicyState,
        mode: PolicyMode,
    ) -> Result<(Tensor, Dist), AgentError> {
        let k = is_first.len() as i64;
        if state.slots() as i64 != k {
            return Err(shape_err("PolicyState slots", k, state.slots()));
        }
        match (image, self.cfg.obs.image) {
            (Some(x), Some((h, w, c))) => check("policy image", x, &[k, h, w, c], &[Kind::Uint8])?,
            (None, None) => {}
            (x, want) => return Err(shape_err("policy image", want, x.map(|x| x.size()))),
        }
        match (vector, self.cfg.obs.vector) {
            (Some(x), Some(d)) => check("policy vector", x, &[k, d], &[Kind::Float])?,
            (None, None) => {}
            (x, want) => return Err(shape_err("policy vector", want, x.map(|x| x.size()))),
        }
        let _rng = rng_lock();
        reseed(self.cfg.seed, STREAM_POLICY, self.policy_calls);
        self.policy_calls += 1;
        let dev = self.cfg.device;
        let beh = match (&self.beh, mode) {
            (Behaviors::Single(b), _) => b,
            (Behaviors::Explore(p), PolicyMode::Explore) => &p.explore,
            (Behaviors::Explore(p), PolicyMode::Eval) => &p.task,
        };
        let rssm = &self.wm.rssm;
        let (env_action, dist) = tch::no_grad(|| {
            let first = Tensor::from_slice(is_first).to_device(dev);
            let reset = |x: &Tensor| {
                let mut shape = vec![k];
                shape.resize(x.dim(), 1);
                x.where_self(&first.logical_not().view(shape.as_slice()), &x.zeros_like())
            };
            let deter = reset(&state.latent.deter);
            let stoch = reset(&state.latent.stoch);
            let prev = reset(&state.prev_action);
            let image = image.map(|x| x.to_device(dev));
            let vector = vector.map(|x| x.to_device(dev));
            let embed = self.wm.encoder.forward(image.as_ref(), vector.as_ref());
            let deter = rssm.core(&deter, &stoch, &prev);
            let logits = rssm.post_logits(&deter, &embed);
            let stoch = rssm.sample(&logits).detach();
            let latent = RssmState { deter, stoch, logits };
            let dist = beh.policy(&rssm.feat(&latent));
            let sample = dist.sample();
            let (env_action, prev) = match self.cfg.act {
                ActSpace::Discrete(_) => (sample.argmax(-1, true).to_kind(Kind::Float), sample),
                ActSpace::Continuous(_) => {
                    let clipped = sample.clamp(-1.0, 1.0);
                    (clipped.shallow_clone(), clipped)
                }
            };
            *state = PolicyState { latent, prev_action: prev };
            (env_action.to_device(Device::Cpu), dist)
        });
        Ok((env_action, dist))
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{tiny, IMAGE_AND_VECTOR, VECTOR};
    use super::*;
    use crate::agent::synthetic_batch;
    use crate::testing::vals;

    #[test]
    fn policy_outputs_have_the_env_shapes_and_ranges_and_is_first_resets_a_slot() {
        // Expected from the contract of `Agent::policy`: discrete → an integer index in [0, n)
        // as [K, 1]; continuous → [K, n] within [−1, 1]; always on the CPU.
        // The reset check compares two agents' draws from libtorch's process-wide generator after
        // identical re-seeds; a test in another thread drawing from it in between would break
        // that, so the test runs alone, in a child process of this test binary.
        if crate::testing::ran_alone_in_child("agent::acting::tests::policy_outputs_have_the_env_shapes_and_ranges_and_is_first_resets_a_slot") {
            return;
        }
        for (obs, act) in [(VECTOR, ActSpace::Discrete(3)), (IMAGE_AND_VECTOR, ActSpace::Continuous(2))] {
            let mut agent = tiny(obs, act, None);
            // Train a few updates so the policy is not the near-uniform fresh one.
            let batch = synthetic_batch(2, 8, &obs, &act, Device::Cpu);
            for _ in 0..3 {
                agent.train(&batch).unwrap();
            }
            let k = 4;
            let obs_at = |i: i64| {
                let image = batch.image.as_ref().map(|x| x.select(1, i).narrow(0, 0, 1).repeat([k, 1, 1, 1]));
                let vector = batch.vector.as_ref().map(|x| x.select(1, i).narrow(0, 0, 1).repeat([k, 1]));
                (image, vector)
            };
            let mut state = agent.initial_state(k as usize);
            for i in 0..6 {
                let (image, vector) = obs_at(i);
                let a = agent.policy(image.as_ref(), vector.as_ref(), &[i == 0; 4], &mut state, PolicyMode::Explore).unwrap();
                assert_eq!(a.device(), Device::Cpu);
                let v = vals(&a);
                match act {
                    ActSpace::Discrete(n) => {
                        assert_eq!(a.size(), vec![k, 1]);
                        assert!(v.iter().all(|x| x.fract() == 0.0 && (0.0..n as f64).contains(x)), "{v:?}");
                    }
                    ActSpace::Continuous(n) => {
                        assert_eq!(a.size(), vec![k, n]);
                        assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)), "{v:?}");
                    }
                }
            }
            // Slot 1 restarts on the first observation, the others go on; a fresh state shown
            // the same observation must give slot 1 the same distribution. The posterior sample
            // is random, so compare after re-seeding both calls identically: the same call
            // counter on two agents with the same seed and weights.
            let dir = std::env::temp_dir().join(format!("learner-agent-reset-{}-{:?}", std::process::id(), act));
            agent.save(&dir).unwrap();
            let mut twin = tiny(obs, act, None);
            twin.load(&dir).unwrap();
            std::fs::remove_dir_all(&dir).unwrap();
            let (image, vector) = obs_at(0);
            let mut fresh = twin.initial_state(k as usize);
            let (_, d_reset) = agent.act(image.as_ref(), vector.as_ref(), &[false, true, false, false], &mut state, PolicyMode::Explore).unwrap();
            let (_, d_fresh) = twin.act(image.as_ref(), vector.as_ref(), &[false; 4], &mut fresh, PolicyMode::Explore).unwrap();
            let params = |d: &Dist| match d {
                Dist::Categorical { logp } => vals(logp),
                Dist::Normal { mean, std } => [vals(mean), vals(std)].concat(),
            };
            let per_slot = |p: Vec<f64>, slot: usize| -> Vec<f64> {
                let w = p.len() / k as usize;
                match act {
                    ActSpace::Discrete(_) => p[slot * w..(slot + 1) * w].to_vec(),
                    // mean and std are stacked: [mean K×n, std K×n].
                    ActSpace::Continuous(n) => {
                        let n = n as usize;
                        let (m, s) = p.split_at(k as usize * n);
                        [&m[slot * n..(slot + 1) * n], &s[slot * n..(slot + 1) * n]].concat()
                    }
                }
            };
            let (reset, fresh_p) = (params(&d_reset), params(&d_fresh));
            assert_eq!(per_slot(reset.clone(), 1), per_slot(fresh_p.clone(), 1), "{act:?}: reset slot = fresh slot");
            // The slots that were not reset remember their history and differ.
            assert_ne!(per_slot(reset, 0), per_slot(fresh_p, 0), "{act:?}: continuing slot");
        }
    }
}
