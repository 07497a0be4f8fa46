//! gymnasium's `Pendulum-v1`, including its `TimeLimit` of 200 steps.
//!
//! The dynamics, cost, clipping and update order follow gymnasium's `pendulum.py` exactly
//! (`newth` uses the already clipped `newthdot`). Two differences are deliberate and documented:
//! observations are `f64` rather than gymnasium's `float32` (the replay buffer rounds them to
//! `f32` anyway), and the initial state comes from a ChaCha8 generator seeded by the reset seed,
//! so the same seed gives the same episode here but not the same numbers as numpy's PCG64.

use std::f64::consts::PI;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{BoxSpace, Env, EnvError, Step};

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const M: f64 = 1.0;
const L: f64 = 1.0;

/// The seed an env uses when it is reset with `None` before ever being seeded. gymnasium would
/// draw from OS entropy here; a fixed seed keeps unseeded runs reproducible.
pub const DEFAULT_SEED: u64 = 0;

/// The knobs gymnasium exposes for `Pendulum-v1`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PendulumConfig {
    /// Gravity; gymnasium's default is 10.0 (not 9.81).
    pub g: f64,
    /// gymnasium registers `Pendulum-v1` with `max_episode_steps=200`.
    pub max_episode_steps: usize,
}

impl Default for PendulumConfig {
    fn default() -> Self {
        Self { g: 10.0, max_episode_steps: 200 }
    }
}

/// Wraps `x` into `[-π, π)` like gymnasium's `angle_normalize` (Python's `%` is a floored
/// modulo, which `rem_euclid` matches for a positive divisor).
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

#[derive(Clone, Debug)]
pub struct Pendulum {
    config: PendulumConfig,
    obs_space: BoxSpace,
    act_space: BoxSpace,
    rng: ChaCha8Rng,
    /// `(th, thdot)`; `None` until reset and again once the episode is cut.
    state: Option<(f64, f64)>,
    elapsed: usize,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        Self::with_config(PendulumConfig::default()).expect("default pendulum config is valid")
    }

    pub fn with_config(config: PendulumConfig) -> Result<Self, EnvError> {
        if !config.g.is_finite() {
            return Err(EnvError::InvalidConfig(format!("pendulum: g must be finite, got {}", config.g)));
        }
        if config.max_episode_steps == 0 {
            return Err(EnvError::InvalidConfig("pendulum: max_episode_steps must be > 0".into()));
        }
        Ok(Self {
            config,
            obs_space: BoxSpace::new(vec![-1.0, -1.0, -MAX_SPEED], vec![1.0, 1.0, MAX_SPEED])?,
            act_space: BoxSpace::new(vec![-MAX_TORQUE], vec![MAX_TORQUE])?,
            rng: ChaCha8Rng::seed_from_u64(DEFAULT_SEED),
            state: None,
            elapsed: 0,
        })
    }

    pub fn config(&self) -> &PendulumConfig {
        &self.config
    }

    /// `(th, thdot)` of the running episode, if any.
    pub fn state(&self) -> Option<(f64, f64)> {
        self.state
    }

    /// Steps taken in the running episode (what `TimeLimit` counts).
    pub fn elapsed_steps(&self) -> usize {
        self.elapsed
    }

    /// Puts the pendulum in a chosen state, like assigning `env.unwrapped.state` in gymnasium,
    /// so that tests and demonstrations can start from a known point. Starts an episode (with
    /// a zero step count) if none is running; otherwise keeps the step count.
    pub fn set_state(&mut self, th: f64, thdot: f64) {
        if self.state.is_none() {
            self.elapsed = 0;
        }
        self.state = Some((th, thdot));
    }

    fn obs(th: f64, thdot: f64) -> Vec<f64> {
        vec![th.cos(), th.sin(), thdot]
    }
}

impl Env for Pendulum {
    fn id(&self) -> &str {
        "Pendulum-v1"
    }
    fn observation_space(&self) -> &BoxSpace {
        &self.obs_space
    }
    fn action_space(&self) -> &BoxSpace {
        &self.act_space
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        // gymnasium draws uniform(low=-[π, 1], high=[π, 1]): th first, then thdot.
        let th = self.rng.random_range(-PI..PI);
        let thdot = self.rng.random_range(-1.0..1.0);
        self.state = Some((th, thdot));
        self.elapsed = 0;
        Ok(Self::obs(th, thdot))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if action.len() != 1 {
            return Err(EnvError::ActionShape { expected: 1, got: action.len() });
        }
        let (th, thdot) = self.state.ok_or(EnvError::NotReset)?;
        let g = self.config.g;
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let newthdot =
            (thdot + (3.0 * g / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT).clamp(-MAX_SPEED, MAX_SPEED);
        let newth = th + newthdot * DT;
        self.elapsed += 1;
        let truncated = self.elapsed >= self.config.max_episode_steps;
        self.state = if truncated { None } else { Some((newth, newthdot)) };
        Ok(Step { obs: Self::obs(newth, newthdot), reward: -cost, terminated: false, truncated })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_close(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }

    /// Expected values were computed separately with Python's `math` module from gymnasium's
    /// formulas, not with this code.
    #[test]
    fn hand_computed_steps_match_gymnasium_formulas() {
        type Case = ((f64, f64, f64), [f64; 3], f64);
        let cases: [Case; 5] = [
            ((0.3, -0.7, 1.5), [0.9590033824526658, 0.283394623174728, -0.2533598450039953], -0.1412499999999999),
            // Torque 3.0 is clipped to 2.0; th = 4.0 is normalised to 4 - 2π in the cost.
            ((4.0, 7.9, 3.0), [-0.32477050902178434, -0.9457928507182379, 7.632398128519054], -11.457935146920741),
            ((-3.0, -7.5, -2.5), [-0.9679905609186946, 0.2509866011808418, -7.9058400060449], -14.629),
            // newthdot = 8.95 is clipped to 8, and newth uses the clipped speed.
            ((1.5, 7.9, 2.0), [-0.32328956686350335, 0.9463000876874145, 8.0], -8.495),
            ((-7.0, 0.0, 0.0), [0.7374889237454102, -0.6753592283761557, -0.49273994903909185], -0.5138233038432242),
        ];
        for ((th, thdot, u), obs, reward) in cases {
            let mut env = Pendulum::new();
            env.reset(Some(0)).unwrap();
            env.set_state(th, thdot);
            let s = env.step(&[u]).unwrap();
            assert_close(&s.obs, &obs);
            assert!((s.reward - reward).abs() < 1e-12, "{} vs {reward}", s.reward);
            assert!(!s.terminated && !s.truncated);
        }
    }

    #[test]
    fn update_order_uses_new_speed_for_new_angle() {
        let mut env = Pendulum::new();
        env.set_state(0.3, -0.7);
        env.step(&[1.5]).unwrap();
        let (th, thdot) = env.state().unwrap();
        let expected_thdot = -0.7 + (15.0 * 0.3f64.sin() + 3.0 * 1.5) * 0.05;
        assert!((thdot - expected_thdot).abs() < 1e-12);
        assert!((th - (0.3 + expected_thdot * 0.05)).abs() < 1e-12);
    }

    #[test]
    fn action_is_clipped_to_max_torque() {
        let run = |u: f64| {
            let mut env = Pendulum::new();
            env.set_state(0.5, 0.25);
            env.step(&[u]).unwrap()
        };
        assert_eq!(run(100.0), run(2.0));
        assert_eq!(run(-2.5), run(-2.0));
        assert_ne!(run(1.9), run(2.0));
    }

    #[test]
    fn truncates_at_exactly_200_steps_and_never_terminates() {
        let mut env = Pendulum::new();
        env.reset(Some(5)).unwrap();
        for t in 1..=200 {
            let s = env.step(&[0.0]).unwrap();
            assert!(!s.terminated);
            assert_eq!(s.truncated, t == 200, "step {t}");
            assert!(env.observation_space().contains(&s.obs));
        }
        assert_eq!(env.step(&[0.0]), Err(EnvError::NotReset));
        env.reset(None).unwrap();
        assert_eq!(env.elapsed_steps(), 0);
        assert!(!env.step(&[0.0]).unwrap().truncated);
    }

    #[test]
    fn custom_time_limit() {
        let mut env =
            Pendulum::with_config(PendulumConfig { max_episode_steps: 3, ..PendulumConfig::default() }).unwrap();
        env.reset(Some(1)).unwrap();
        assert!(!env.step(&[0.0]).unwrap().truncated);
        assert!(!env.step(&[0.0]).unwrap().truncated);
        assert!(env.step(&[0.0]).unwrap().truncated);
        assert!(Pendulum::with_config(PendulumConfig { max_episode_steps: 0, ..PendulumConfig::default() }).is_err());
    }

    fn rollout(env: &mut Pendulum, seed: Option<u64>) -> Vec<Vec<f64>> {
        let mut obs = vec![env.reset(seed).unwrap()];
        for t in 0..50 {
            let u = ((t as f64) * 0.37).sin() * 2.0;
            obs.push(env.step(&[u]).unwrap().obs);
        }
        obs
    }

    #[test]
    fn seeding_is_reproducible() {
        let mut a = Pendulum::new();
        let mut b = Pendulum::new();
        assert_eq!(rollout(&mut a, Some(42)), rollout(&mut b, Some(42)));
        let mut c = Pendulum::new();
        let c0 = c.reset(Some(43)).unwrap();
        assert_ne!(c0, a.reset(Some(42)).unwrap());
        // None continues the generator: a second unseeded reset gives a new start, and the
        // sequence matches an env reseeded the same way.
        let first = a.reset(Some(7)).unwrap();
        let second = a.reset(None).unwrap();
        assert_ne!(first, second);
        b.reset(Some(7)).unwrap();
        assert_eq!(b.reset(None).unwrap(), second);
    }

    #[test]
    fn initial_state_is_in_gymnasium_range() {
        let mut env = Pendulum::new();
        env.reset(Some(0)).unwrap();
        let (mut th_min, mut th_max) = (f64::INFINITY, f64::NEG_INFINITY);
        for _ in 0..2000 {
            env.reset(None).unwrap();
            let (th, thdot) = env.state().unwrap();
            assert!((-PI..PI).contains(&th));
            assert!((-1.0..1.0).contains(&thdot));
            th_min = th_min.min(th);
            th_max = th_max.max(th);
        }
        // The whole circle is used, not just part of it.
        assert!(th_min < -3.0 && th_max > 3.0, "{th_min} {th_max}");
    }

    #[test]
    fn step_before_reset_is_an_error() {
        let mut env = Pendulum::new();
        assert_eq!(env.step(&[0.0]), Err(EnvError::NotReset));
        env.reset(None).unwrap();
        assert_eq!(env.step(&[0.0, 1.0]), Err(EnvError::ActionShape { expected: 1, got: 2 }));
    }

    #[test]
    fn angle_normalize_matches_python_modulo() {
        assert!((angle_normalize(4.0) - (4.0 - 2.0 * PI)).abs() < 1e-15);
        assert!((angle_normalize(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-15);
        assert_eq!(angle_normalize(0.25), 0.25);
        assert!((angle_normalize(PI) + PI).abs() < 1e-15);
    }

    #[test]
    fn spaces_match_gymnasium() {
        let env = Pendulum::new();
        assert_eq!(env.observation_space().low, vec![-1.0, -1.0, -8.0]);
        assert_eq!(env.observation_space().high, vec![1.0, 1.0, 8.0]);
        assert_eq!(env.action_space().low, vec![-2.0]);
        assert_eq!(env.action_space().high, vec![2.0]);
    }
}
