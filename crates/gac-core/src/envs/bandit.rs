//! The x-armed bandit from the proof sketch of the paper's Proposition 1.
//!
//! ```text
//! r(a) = |cos(2π (a − μ0) / (8α))| · ( ε   on [μ0 − 2α, μ0 + 2α]      (local mode, centre μ0)
//!                                     1−ε on [μ0 + 2α, μ0 + 6α]      (global mode, centre μ0 + 4α)
//!                                     0   elsewhere )
//! ```
//!
//! The cosine vanishes at μ0 ± 2α, so the two humps touch at a zero of the reward. A Gaussian
//! policy-gradient method whose mean starts in the local interval follows `sign(r'(μ))` and,
//! for ε < 1/3, never leaves it; the best return it reaches is ε against 1 − ε. A method that
//! moves probability mass towards all positive-advantage actions (DPO/GAC) can escape. The
//! mirrored variant reflects the reward about μ0 (global mode at μ0 − 4α) so that a learner
//! with a bias towards one side of the action box cannot pass by accident.

use crate::env::{BoxSpace, Env, EnvError, Step};

/// Parameters of the Proposition-1 bandit.
///
/// The default puts the local mode at 0, the centre of `[-1, 1]`, because an untrained actor's
/// outputs cluster near 0: the learner then starts inside the local basin, which is the
/// proposition's premise. With α = 0.125 the local interval is `[-0.25, 0.25]` and the global
/// one `[0.25, 0.75]` (mirrored: `[-0.75, -0.25]`), both inside the box.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BanditConfig {
    /// Centre of the local mode.
    pub mu0: f64,
    /// Quarter-width of each hump; the reward's period is 8α.
    pub alpha: f64,
    /// Height of the local hump; the global hump has height 1 − ε.
    pub eps: f64,
    /// Lower bound of the action box.
    pub low: f64,
    /// Upper bound of the action box.
    pub high: f64,
    /// Put the global mode at μ0 − 4α instead of μ0 + 4α.
    pub mirrored: bool,
}

impl Default for BanditConfig {
    fn default() -> Self {
        Self { mu0: 0.0, alpha: 0.125, eps: 0.25, low: -1.0, high: 1.0, mirrored: false }
    }
}

impl BanditConfig {
    /// The default with the global mode on the other side (`BanditMirrored-v0`).
    pub fn mirrored() -> Self {
        Self { mirrored: true, ..Self::default() }
    }

    /// The support `[μ0 − 2α, μ0 + 6α]` (mirrored `[μ0 − 6α, μ0 + 2α]`): where the reward can be
    /// positive.
    pub fn support(&self) -> (f64, f64) {
        if self.mirrored {
            (self.mu0 - 6.0 * self.alpha, self.mu0 + 2.0 * self.alpha)
        } else {
            (self.mu0 - 2.0 * self.alpha, self.mu0 + 6.0 * self.alpha)
        }
    }

    /// Checks the conditions under which the bandit means what Proposition 1 says.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |msg: String| Err(EnvError::InvalidConfig(format!("bandit: {msg}")));
        for (name, v) in
            [("mu0", self.mu0), ("alpha", self.alpha), ("eps", self.eps), ("low", self.low), ("high", self.high)]
        {
            if !v.is_finite() {
                return bad(format!("{name} must be finite, got {v}"));
            }
        }
        if self.alpha <= 0.0 {
            return bad(format!("alpha must be > 0, got {}", self.alpha));
        }
        if !(self.eps > 0.0 && self.eps < 1.0 / 3.0) {
            return bad(format!(
                "eps must satisfy 0 < eps < 1/3 (Proposition 1's condition, under which \
                 policy gradient stays at the local mode), got {}",
                self.eps
            ));
        }
        if self.low >= self.high {
            return bad(format!("action box needs low < high, got [{}, {}]", self.low, self.high));
        }
        let (s_lo, s_hi) = self.support();
        if s_lo < self.low || s_hi > self.high {
            return bad(format!(
                "reward support [{s_lo}, {s_hi}] must lie inside the action box [{}, {}]",
                self.low, self.high
            ));
        }
        Ok(())
    }
}

/// One state, one-dimensional action, one-step episodes. The observation is the constant `[1.0]`
/// (a zero observation would leave the first layer's weights without gradient).
#[derive(Clone, Debug)]
pub struct Bandit {
    config: BanditConfig,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    ready: bool,
}

const OBS: f64 = 1.0;

impl Bandit {
    pub fn new(config: BanditConfig) -> Result<Self, EnvError> {
        config.validate()?;
        Ok(Self {
            obs_space: BoxSpace::new(vec![OBS], vec![OBS])?,
            act_space: BoxSpace::new(vec![config.low], vec![config.high])?,
            config,
            ready: false,
        })
    }

    pub fn config(&self) -> &BanditConfig {
        &self.config
    }

    /// The reward of action `a`, defined on the whole real line (0 outside the support), so
    /// actions outside the box are scored as they are rather than clipped.
    pub fn reward(&self, a: f64) -> f64 {
        let BanditConfig { mu0, alpha, eps, mirrored, .. } = self.config;
        // Reflecting about μ0 turns the mirrored bandit into the plain one; the cosine is even.
        let x = if mirrored { mu0 - a } else { a - mu0 };
        let window = if (-2.0 * alpha..=2.0 * alpha).contains(&x) {
            eps
        } else if (2.0 * alpha..=6.0 * alpha).contains(&x) {
            1.0 - eps
        } else {
            return 0.0;
        };
        (std::f64::consts::PI * x / (4.0 * alpha)).cos().abs() * window
    }

    /// Centre of the local hump (reward ε), where policy gradient gets stuck.
    pub fn local_mode(&self) -> f64 {
        self.config.mu0
    }

    /// Centre of the global hump (reward 1 − ε), the optimal action.
    pub fn global_mode(&self) -> f64 {
        let c = &self.config;
        if c.mirrored {
            c.mu0 - 4.0 * c.alpha
        } else {
            c.mu0 + 4.0 * c.alpha
        }
    }

    /// `[μ0 − 2α, μ0 + 2α]`, the local hump.
    pub fn local_interval(&self) -> (f64, f64) {
        let c = &self.config;
        (c.mu0 - 2.0 * c.alpha, c.mu0 + 2.0 * c.alpha)
    }

    /// The global hump: `[μ0 + 2α, μ0 + 6α]`, mirrored `[μ0 − 6α, μ0 − 2α]`.
    pub fn global_interval(&self) -> (f64, f64) {
        let c = &self.config;
        if c.mirrored {
            (c.mu0 - 6.0 * c.alpha, c.mu0 - 2.0 * c.alpha)
        } else {
            (c.mu0 + 2.0 * c.alpha, c.mu0 + 6.0 * c.alpha)
        }
    }

    /// The best achievable expected reward, 1 − ε.
    pub fn optimal_reward(&self) -> f64 {
        1.0 - self.config.eps
    }
}

impl Env for Bandit {
    fn id(&self) -> &str {
        if self.config.mirrored {
            "BanditMirrored-v0"
        } else {
            "Bandit-v0"
        }
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }
    /// The bandit is deterministic, so the seed has nothing to seed.
    fn reset(&mut self, _seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        self.ready = true;
        Ok(vec![OBS])
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if action.len() != 1 {
            return Err(EnvError::ActionShape { expected: 1, got: action.len() });
        }
        if !self.ready {
            return Err(EnvError::NotReset);
        }
        self.ready = false;
        Ok(Step { obs: vec![OBS], reward: self.reward(action[0]), terminated: true, truncated: false })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn reward_at_known_points() {
        let b = Bandit::new(BanditConfig::default()).unwrap();
        let (mu0, alpha, eps) = (0.0, 0.125, 0.25);
        assert!(close(b.reward(mu0), eps));
        assert!(close(b.reward(mu0 + 4.0 * alpha), 1.0 - eps));
        // Zero crossings of the cosine at the edges of the local hump.
        assert!(b.reward(mu0 + 2.0 * alpha).abs() < 1e-12);
        assert!(b.reward(mu0 - 2.0 * alpha).abs() < 1e-12);
        assert!(b.reward(mu0 + 6.0 * alpha).abs() < 1e-12);
        // Outside the support: exactly 0 even where |cos| is large.
        assert_eq!(b.reward(mu0 - 4.0 * alpha), 0.0);
        assert_eq!(b.reward(mu0 + 8.0 * alpha), 0.0);
        assert_eq!(b.reward(-1.0), 0.0);
        // Half-way up each hump: |cos(π/4)| times the window height.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!(close(b.reward(mu0 + alpha), eps * h));
        assert!(close(b.reward(mu0 - alpha), eps * h));
        assert!(close(b.reward(mu0 + 3.0 * alpha), (1.0 - eps) * h));
        assert!(close(b.reward(mu0 + 5.0 * alpha), (1.0 - eps) * h));
    }

    #[test]
    fn helpers_describe_the_humps() {
        let b = Bandit::new(BanditConfig::default()).unwrap();
        assert_eq!(b.local_mode(), 0.0);
        assert_eq!(b.global_mode(), 0.5);
        assert_eq!(b.local_interval(), (-0.25, 0.25));
        assert_eq!(b.global_interval(), (0.25, 0.75));
        assert_eq!(b.optimal_reward(), 0.75);
        // The global mode is the argmax over a fine grid of the box.
        let best =
            (0..=2000).map(|i| -1.0 + i as f64 * 0.001).max_by(|x, y| b.reward(*x).total_cmp(&b.reward(*y))).unwrap();
        assert!((best - b.global_mode()).abs() < 1e-9, "{best}");
    }

    #[test]
    fn mirrored_puts_the_high_reward_on_the_other_side() {
        let plain = Bandit::new(BanditConfig::default()).unwrap();
        let m = Bandit::new(BanditConfig::mirrored()).unwrap();
        assert_eq!(m.local_mode(), plain.local_mode());
        assert_eq!(m.global_mode(), -0.5);
        assert_eq!(m.global_interval(), (-0.75, -0.25));
        assert!(close(m.reward(-0.5), 0.75));
        assert_eq!(m.reward(0.5), 0.0);
        assert!(close(m.reward(0.0), 0.25));
        for i in 0..=200 {
            let a = -1.0 + i as f64 * 0.01;
            assert!(close(m.reward(a), plain.reward(-a)), "a = {a}");
        }
    }

    #[test]
    fn validation_refuses_bad_configs() {
        let base = BanditConfig::default();
        let with = |f: &dyn Fn(&mut BanditConfig)| {
            let mut c = base.clone();
            f(&mut c);
            Bandit::new(c)
        };
        assert!(with(&|c| c.alpha = 0.0).is_err());
        assert!(with(&|c| c.alpha = -0.1).is_err());
        let err = with(&|c| c.eps = 1.0 / 3.0).unwrap_err();
        assert!(err.to_string().contains("1/3"), "{err}");
        assert!(with(&|c| c.eps = 0.5).is_err());
        assert!(with(&|c| c.eps = 0.0).is_err());
        assert!(with(&|c| c.eps = f64::NAN).is_err());
        // Support [0.5 - 0.25, 0.5 + 0.75] = [0.25, 1.25] sticks out of [-1, 1].
        let err = with(&|c| c.mu0 = 0.5).unwrap_err();
        assert!(err.to_string().contains("support"), "{err}");
        // The mirrored support is checked on its own side.
        assert!(with(&|c| {
            c.mu0 = -0.5;
            c.mirrored = true
        })
        .is_err());
        assert!(with(&|c| c.mu0 = -0.5).is_ok());
        assert!(with(&|c| c.high = f64::INFINITY).is_err());
        assert!(with(&|c| c.low = 2.0).is_err());
    }

    #[test]
    fn one_step_episodes() {
        let mut b = Bandit::new(BanditConfig::default()).unwrap();
        assert_eq!(b.step(&[0.0]), Err(EnvError::NotReset));
        assert_eq!(b.reset(Some(7)).unwrap(), vec![1.0]);
        let s = b.step(&[0.5]).unwrap();
        assert!(s.terminated && !s.truncated);
        assert!(close(s.reward, 0.75));
        assert_eq!(s.obs, vec![1.0]);
        assert_eq!(b.step(&[0.5]), Err(EnvError::NotReset));
        b.reset(None).unwrap();
        assert!(b.step(&[0.0]).is_ok());
        b.reset(None).unwrap();
        assert_eq!(b.step(&[0.0, 0.0]), Err(EnvError::ActionShape { expected: 1, got: 2 }));
    }

    #[test]
    fn support_spans_both_humps() {
        assert_eq!(BanditConfig::default().support(), (-0.25, 0.75));
        assert_eq!(BanditConfig::mirrored().support(), (-0.75, 0.25));
    }
}
