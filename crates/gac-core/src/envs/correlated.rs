//! A one-state bandit whose good actions are correlated across dimensions.
//!
//! ```text
//! r(a) = max( exp(−‖a − c·1‖² / (2w²)), exp(−‖a + c·1‖² / (2w²)) ),   a ∈ [-1, 1]^d
//! ```
//!
//! The good actions form two clusters on the diagonal, around `(+c, …, +c)` and `(−c, …, −c)`.
//! A policy that samples each dimension independently and covers both clusters must also put
//! mass on the mixed-sign corners such as `(+c, −c)`, where the reward is about 0 (for the
//! defaults `exp(−2c²/w²) = exp(−32)` in two dimensions). An autoregressive actor, which samples
//! each coordinate given the previous ones, can put all its mass on the two clusters.

use crate::env::{BoxSpace, Env, EnvError, Step};

/// Parameters of the correlated bandit.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CorrelatedConfig {
    /// Action dimension; at least 2, since one dimension has nothing to correlate.
    pub dim: usize,
    /// Each cluster centre is `±c` in every coordinate.
    pub c: f64,
    /// Width (standard deviation) of each Gaussian bump.
    pub width: f64,
}

impl Default for CorrelatedConfig {
    fn default() -> Self {
        Self { dim: 2, c: 0.6, width: 0.15 }
    }
}

impl CorrelatedConfig {
    /// Requires the centres strictly inside `[-1, 1]^d` (so they are reachable and distinct)
    /// and a positive finite width.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |msg: String| Err(EnvError::InvalidConfig(format!("correlated bandit: {msg}")));
        if self.dim < 2 {
            return bad(format!("dim must be >= 2, got {}", self.dim));
        }
        if !(self.c.is_finite() && self.c > 0.0 && self.c <= 1.0) {
            return bad(format!(
                "c must satisfy 0 < c <= 1 so that both centres are distinct and inside [-1, 1]^d, got {}",
                self.c
            ));
        }
        if !(self.width.is_finite() && self.width > 0.0) {
            return bad(format!("width must be finite and > 0, got {}", self.width));
        }
        Ok(())
    }
}

/// One state (observation `[1.0]`), actions in `[-1, 1]^d`, one-step episodes.
#[derive(Clone, Debug)]
pub struct CorrelatedBandit {
    config: CorrelatedConfig,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    ready: bool,
}

const OBS: f64 = 1.0;

impl CorrelatedBandit {
    pub fn new(config: CorrelatedConfig) -> Result<Self, EnvError> {
        config.validate()?;
        Ok(Self {
            obs_space: BoxSpace::new(vec![OBS], vec![OBS])?,
            act_space: BoxSpace::uniform(config.dim, -1.0, 1.0)?,
            config,
            ready: false,
        })
    }

    pub fn config(&self) -> &CorrelatedConfig {
        &self.config
    }

    /// Squared distances to the `+c` and `−c` centres.
    fn sq_dists(&self, a: &[f64]) -> (f64, f64) {
        let c = self.config.c;
        a.iter().fold((0.0, 0.0), |(p, m), &x| (p + (x - c) * (x - c), m + (x + c) * (x + c)))
    }

    /// The reward of `a`; defined everywhere, so actions outside the box are scored as they are.
    ///
    /// # Panics
    /// If `a.len()` is not the configured dimension.
    pub fn reward(&self, a: &[f64]) -> f64 {
        assert_eq!(a.len(), self.config.dim, "correlated bandit: action length");
        let (p, m) = self.sq_dists(a);
        let w = self.config.width;
        (-p.min(m) / (2.0 * w * w)).exp()
    }

    /// Whether `a` lies within `radius` (Euclidean) of either cluster centre, for asking where a
    /// learned policy put its mass.
    pub fn in_good_cluster(&self, a: &[f64], radius: f64) -> bool {
        if a.len() != self.config.dim {
            return false;
        }
        let (p, m) = self.sq_dists(a);
        p.min(m) <= radius * radius
    }

    /// The two cluster centres, `+c·1` and `−c·1`.
    pub fn centres(&self) -> [Vec<f64>; 2] {
        let c = self.config.c;
        [vec![c; self.config.dim], vec![-c; self.config.dim]]
    }
}

impl Env for CorrelatedBandit {
    fn id(&self) -> &str {
        "CorrelatedBandit-v0"
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }
    /// Deterministic, so the seed has nothing to seed.
    fn reset(&mut self, _seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.ready = true;
        Ok(vec![OBS])
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if action.len() != self.config.dim {
            return Err(EnvError::ActionShape { expected: self.config.dim, got: action.len() });
        }
        if !self.ready {
            return Err(EnvError::NotReset);
        }
        self.ready = false;
        Ok(Step { obs: vec![OBS], reward: self.reward(action), terminated: true, truncated: false })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_clusters_pay_and_off_diagonal_corners_do_not() {
        let b = CorrelatedBandit::new(CorrelatedConfig::default()).unwrap();
        assert_eq!(b.reward(&[0.6, 0.6]), 1.0);
        assert_eq!(b.reward(&[-0.6, -0.6]), 1.0);
        assert!(b.reward(&[0.6, -0.6]) < 1e-12);
        assert!(b.reward(&[-0.6, 0.6]) < 1e-12);
        // exp(-2 c^2 / w^2) = exp(-32) at the mixed corners, computed independently.
        assert!((b.reward(&[0.6, -0.6]) - (-32.0f64).exp()).abs() < 1e-20);
        // One width away along one axis: exp(-1/2).
        assert!((b.reward(&[0.75, 0.6]) - (-0.5f64).exp()).abs() < 1e-12);
        // The origin is between the clusters and pays little.
        assert!(b.reward(&[0.0, 0.0]) < 1e-6);
    }

    #[test]
    fn independent_marginals_cannot_cover_it() {
        // A product policy that puts half its mass on ±c in each coordinate independently
        // earns about half of what the correlated policy does.
        let b = CorrelatedBandit::new(CorrelatedConfig::default()).unwrap();
        let mut product = 0.0;
        for &x in &[0.6, -0.6] {
            for &y in &[0.6, -0.6] {
                product += 0.25 * b.reward(&[x, y]);
            }
        }
        let correlated = 0.5 * b.reward(&[0.6, 0.6]) + 0.5 * b.reward(&[-0.6, -0.6]);
        assert!((product - 0.5).abs() < 1e-9, "{product}");
        assert_eq!(correlated, 1.0);
    }

    #[test]
    fn higher_dimensions_and_cluster_membership() {
        let b = CorrelatedBandit::new(CorrelatedConfig { dim: 4, ..CorrelatedConfig::default() }).unwrap();
        assert_eq!(b.action_space().dim(), 4);
        assert_eq!(b.reward(&[0.6; 4]), 1.0);
        assert!(b.reward(&[0.6, 0.6, 0.6, -0.6]) < 1e-12);
        assert!(b.in_good_cluster(&[0.65, 0.55, 0.6, 0.6], 0.1));
        assert!(b.in_good_cluster(&[-0.6; 4], 0.0));
        assert!(!b.in_good_cluster(&[0.6, 0.6, 0.6, -0.6], 0.5));
        assert!(!b.in_good_cluster(&[0.6; 3], 10.0));
        let [p, m] = b.centres();
        assert_eq!(p, vec![0.6; 4]);
        assert_eq!(m, vec![-0.6; 4]);
    }

    #[test]
    fn validation() {
        let base = CorrelatedConfig::default();
        assert!(CorrelatedBandit::new(CorrelatedConfig { dim: 1, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(CorrelatedConfig { c: 0.0, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(CorrelatedConfig { c: 1.5, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(CorrelatedConfig { c: f64::NAN, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(CorrelatedConfig { width: 0.0, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(CorrelatedConfig { width: f64::INFINITY, ..base.clone() }).is_err());
        assert!(CorrelatedBandit::new(base).is_ok());
    }

    #[test]
    fn one_step_episodes() {
        let mut b = CorrelatedBandit::new(CorrelatedConfig::default()).unwrap();
        assert_eq!(b.step(&[0.6, 0.6]), Err(EnvError::NotReset));
        b.reset(Some(1)).unwrap();
        let s = b.step(&[0.6, 0.6]).unwrap();
        assert!(s.terminated && !s.truncated);
        assert_eq!(s.reward, 1.0);
        assert_eq!(b.step(&[0.6, 0.6]), Err(EnvError::NotReset));
        b.reset(None).unwrap();
        assert_eq!(b.step(&[0.6]), Err(EnvError::ActionShape { expected: 2, got: 1 }));
    }
}
