//! What the training loop needs from an algorithm: act, learn from replay, and checkpoint.
//! GAC, TD3 and SAC implement [`Agent`], so one loop (and one CSV format) serves them all.

use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::NnError;

use crate::replay::ReplayBuffer;

/// Named scalars from one update, in a fixed order (CSV columns keep these names everywhere).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub values: Vec<(&'static str, f64)>,
}

impl UpdateStats {
    pub fn get(&self, name: &str) -> Option<f64> {
        self.values.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }
    pub fn push(&mut self, name: &'static str, value: f64) {
        self.values.push((name, value));
    }
}

/// An off-policy agent acting in [-1, 1]^act_dim (the loop maps actions to the env's bounds).
pub trait Agent: Send {
    /// `"gac"`, `"td3"` or `"sac"`.
    fn name(&self) -> &'static str;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;

    /// Actions for `rows` observations (`[rows, obs_dim]` into `[rows, act_dim]`), without
    /// exploration noise. `deterministic`: the policy's point action (TD3: the actor's output;
    /// GAC: the per-dimension median, tau = 0.5); otherwise a sample of the policy.
    fn predict(&mut self, obs: &[f32], rows: usize, deterministic: bool, out: &mut [f32]);

    /// The action to take while training at environment step `step`: a policy sample plus the
    /// algorithm's exploration noise, clamped to [-1, 1]; random numbers come from the
    /// (seed, explore, step) stream.
    fn explore(&mut self, obs: &[f32], step: u64, out: &mut [f32]);

    /// One gradient iteration on a minibatch drawn from `replay`.
    fn update(&mut self, replay: &ReplayBuffer) -> UpdateStats;

    /// Number of `update` calls so far (it keys the random streams, so it is checkpointed).
    fn iterations(&self) -> u64;

    /// Every tensor and counter needed to continue bit-identically, under `prefix`.
    fn write_checkpoint(&self, prefix: &str, w: &mut TensorWriter);
    fn read_checkpoint(&mut self, prefix: &str, f: &TensorFile) -> Result<(), NnError>;

    /// The first of the checkpoint's tensors (parameters, target networks, optimiser moments)
    /// holding a NaN or an infinity, by name: the agent has diverged. It costs a copy of the
    /// agent's checkpoint; the trainer asks at each evaluation.
    fn non_finite_tensor(&self) -> Option<String> {
        let mut w = TensorWriter::new();
        self.write_checkpoint("agent", &mut w);
        w.first_non_finite().map(str::to_string)
    }
}
