//! The environment interface the trainer talks to, with gymnasium's semantics.
//!
//! Observations and actions are `f64` at this boundary because gymnasium and MuJoCo work in
//! double precision; the learner converts to `f32` when it stores transitions. The trainer never
//! hands an env a raw actor output: actors live in `[-1, 1]^d` and [`BoxSpace::from_unit`] maps
//! them into the env's own bounds, so every env sees actions in the units it documents.

use std::fmt;

/// A box space: per-dimension bounds.
///
/// Observation spaces may be unbounded (MuJoCo's are `(-inf, inf)`); action spaces must be
/// finite, because the actor's `[-1, 1]` output is mapped linearly onto them.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BoxSpace {
    pub low: Vec<f64>,
    pub high: Vec<f64>,
}

impl BoxSpace {
    /// Refuses mismatched lengths, NaN bounds and `low > high`, so that every later map and
    /// containment test has a meaning. Infinite bounds are allowed (observation spaces).
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Result<Self, EnvError> {
        if low.len() != high.len() {
            return Err(EnvError::InvalidConfig(format!(
                "box space bounds have different lengths: low has {}, high has {}",
                low.len(),
                high.len()
            )));
        }
        for (i, (&l, &h)) in low.iter().zip(&high).enumerate() {
            if l.is_nan() || h.is_nan() {
                return Err(EnvError::InvalidConfig(format!("box space bound {i} is NaN (low {l}, high {h})")));
            }
            if l > h {
                return Err(EnvError::InvalidConfig(format!("box space bound {i} has low {l} > high {h}")));
            }
        }
        Ok(Self { low, high })
    }

    /// The same bounds in every dimension, the common case for action spaces.
    pub fn uniform(dim: usize, low: f64, high: f64) -> Result<Self, EnvError> {
        Self::new(vec![low; dim], vec![high; dim])
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// True when every bound is finite, which [`BoxSpace::from_unit`] and
    /// [`BoxSpace::to_unit`] need to mean anything.
    pub fn is_bounded(&self) -> bool {
        self.low.iter().chain(&self.high).all(|x| x.is_finite())
    }

    /// Maps an actor output in `[-1, 1]^d` linearly onto `[low, high]`.
    ///
    /// The input is clamped to `[-1, 1]` first (exploration noise can push it out), and the
    /// result is written as a convex combination of the bounds and clamped, so that `-1` and `1`
    /// land exactly on `low` and `high` and rounding never leaves the box. A NaN input stays NaN
    /// so that [`Checked`] can report it rather than it being silently moved into the box.
    /// Only meaningful for bounded spaces.
    ///
    /// # Panics
    /// If `unit` or `out` does not have length `dim()`.
    pub fn from_unit(&self, unit: &[f32], out: &mut [f64]) {
        assert_eq!(unit.len(), self.dim(), "from_unit: input length vs space dim");
        assert_eq!(out.len(), self.dim(), "from_unit: output length vs space dim");
        for (i, (o, &u)) in out.iter_mut().zip(unit).enumerate() {
            let (l, h) = (self.low[i], self.high[i]);
            let u = f64::from(u).clamp(-1.0, 1.0);
            let x = 0.5 * (1.0 - u) * l + 0.5 * (1.0 + u) * h;
            *o = x.clamp(l, h);
        }
    }

    /// The inverse of [`BoxSpace::from_unit`], clamped into `[-1, 1]`; a degenerate dimension
    /// (`low == high`) maps to 0, the centre of the unit interval.
    ///
    /// # Panics
    /// If `action` or `out` does not have length `dim()`.
    pub fn to_unit(&self, action: &[f64], out: &mut [f32]) {
        assert_eq!(action.len(), self.dim(), "to_unit: input length vs space dim");
        assert_eq!(out.len(), self.dim(), "to_unit: output length vs space dim");
        for (i, (o, &a)) in out.iter_mut().zip(action).enumerate() {
            let (l, h) = (self.low[i], self.high[i]);
            let width = h - l;
            *o = if width > 0.0 { ((2.0 * (a - l) / width - 1.0).clamp(-1.0, 1.0)) as f32 } else { 0.0 };
        }
    }

    /// Inclusive on both ends; false on a length mismatch or any NaN.
    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.dim() && x.iter().zip(self.low.iter().zip(&self.high)).all(|(&v, (&l, &h))| v >= l && v <= h)
    }
}

/// The result of one environment step.
///
/// `terminated` and `truncated` are kept apart because only a true terminal state cuts the
/// bootstrap: a time-limit cut (`truncated`) still has a future the critic must value.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// A gymnasium-style environment.
///
/// `Send` so that evaluation episodes can run on other threads.
pub trait Env: Send {
    fn id(&self) -> &str;
    fn observation_space(&self) -> &BoxSpace;
    fn action_space(&self) -> &BoxSpace;
    /// gymnasium's `reset(seed=...)`: `Some(seed)` reseeds the env's generator, `None`
    /// continues it.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError>;
    /// `action` is in the env's own bounds (not `[-1, 1]`); a wrong length is an error.
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;
}

/// Lets `Checked<Box<dyn Env>>` wrap envs that are only known at run time (the registry, Python).
impl<E: Env + ?Sized> Env for Box<E> {
    fn id(&self) -> &str {
        (**self).id()
    }
    fn observation_space(&self) -> &BoxSpace {
        (**self).observation_space()
    }
    fn action_space(&self) -> &BoxSpace {
        (**self).action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        (**self).step(action)
    }
}

/// Why an environment call failed.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvError {
    /// The action did not have the action space's dimension.
    ActionShape { expected: usize, got: usize },
    /// A NaN or infinity; `what` is `"observation"`, `"reward"` or `"action"`.
    NonFinite { what: &'static str, index: usize, value: f64 },
    /// A configuration that cannot describe a working env.
    InvalidConfig(String),
    /// `step` before the first `reset`, or after the episode ended.
    NotReset,
    /// Output outside the env's contract: an observation of the wrong length or not numeric, a
    /// reward that is not a number, a result of the wrong arity.
    Malformed(String),
    /// A failure inside an external backend (e.g. a Python exception's message).
    Backend(String),
}

impl fmt::Display for EnvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EnvError::ActionShape { expected, got } => {
                write!(f, "action has {got} dimensions but the action space has {expected}")
            }
            EnvError::NonFinite { what, index, value } => {
                write!(f, "non-finite {what} at index {index}: {value} (refusing to train on it)")
            }
            EnvError::InvalidConfig(msg) => write!(f, "invalid environment config: {msg}"),
            EnvError::NotReset => write!(f, "step called before reset or after the episode ended; call reset first"),
            EnvError::Malformed(msg) => write!(f, "{msg}"),
            EnvError::Backend(msg) => write!(f, "{msg}"),
        }
    }
}

impl std::error::Error for EnvError {}

fn check_finite(what: &'static str, values: &[f64]) -> Result<(), EnvError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFinite { what, index, value: values[index] }),
        None => Ok(()),
    }
}

/// Wraps any env so that a NaN or infinity in an action, observation or reward becomes an
/// [`EnvError::NonFinite`] instead of a poisoned replay buffer, and a wrong-length action or
/// observation is caught at the boundary rather than deep inside a matrix multiply.
///
/// An observation of the wrong length is [`EnvError::Malformed`]: the env broke its own declared
/// space.
#[derive(Clone, Debug)]
pub struct Checked<E: Env> {
    inner: E,
}

impl<E: Env> Checked<E> {
    pub fn new(inner: E) -> Self {
        Self { inner }
    }
    pub fn inner(&self) -> &E {
        &self.inner
    }
    pub fn inner_mut(&mut self) -> &mut E {
        &mut self.inner
    }
    pub fn into_inner(self) -> E {
        self.inner
    }

    fn check_obs(&self, obs: &[f64]) -> Result<(), EnvError> {
        let expected = self.inner.observation_space().dim();
        if obs.len() != expected {
            return Err(EnvError::Malformed(format!(
                "the observation has length {} but the observation space has {expected} dimensions",
                obs.len()
            )));
        }
        check_finite("observation", obs)
    }
}

impl<E: Env> Env for Checked<E> {
    fn id(&self) -> &str {
        self.inner.id()
    }
    fn observation_space(&self) -> &BoxSpace {
        self.inner.observation_space()
    }
    fn action_space(&self) -> &BoxSpace {
        self.inner.action_space()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        let obs = self.inner.reset(seed)?;
        self.check_obs(&obs)?;
        Ok(obs)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let expected = self.inner.action_space().dim();
        if action.len() != expected {
            return Err(EnvError::ActionShape { expected, got: action.len() });
        }
        check_finite("action", action)?;
        let step = self.inner.step(action)?;
        self.check_obs(&step.obs)?;
        check_finite("reward", std::slice::from_ref(&step.reward))?;
        Ok(step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Emits whatever observation and reward it is told to, to exercise [`Checked`].
    struct Scripted {
        obs_space: BoxSpace,
        act_space: BoxSpace,
        obs: Vec<f64>,
        reward: f64,
        steps: usize,
    }

    impl Scripted {
        fn new(obs: Vec<f64>, reward: f64) -> Self {
            Self {
                obs_space: BoxSpace::uniform(2, f64::NEG_INFINITY, f64::INFINITY).unwrap(),
                act_space: BoxSpace::uniform(3, -1.0, 1.0).unwrap(),
                obs,
                reward,
                steps: 0,
            }
        }
    }

    impl Env for Scripted {
        fn id(&self) -> &str {
            "Scripted-v0"
        }
        fn observation_space(&self) -> &BoxSpace {
            &self.obs_space
        }
        fn action_space(&self) -> &BoxSpace {
            &self.act_space
        }
        fn reset(&mut self, _seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
            Ok(self.obs.clone())
        }
        fn step(&mut self, _action: &[f64]) -> Result<Step, EnvError> {
            self.steps += 1;
            Ok(Step { obs: self.obs.clone(), reward: self.reward, terminated: false, truncated: false })
        }
    }

    #[test]
    fn checked_passes_finite_values_through() {
        let mut env = Checked::new(Scripted::new(vec![0.5, -2.0], 1.5));
        assert_eq!(env.reset(None).unwrap(), vec![0.5, -2.0]);
        let s = env.step(&[0.0, 0.1, -0.1]).unwrap();
        assert_eq!(s.obs, vec![0.5, -2.0]);
        assert_eq!(s.reward, 1.5);
    }

    #[test]
    fn checked_reports_nan_observation_with_index() {
        let mut env = Checked::new(Scripted::new(vec![0.0, f64::NAN], 0.0));
        match env.reset(Some(1)) {
            Err(EnvError::NonFinite { what, index, value }) => {
                assert_eq!(what, "observation");
                assert_eq!(index, 1);
                assert!(value.is_nan());
            }
            other => panic!("expected NonFinite, got {other:?}"),
        }
        match env.step(&[0.0; 3]) {
            Err(EnvError::NonFinite { what: "observation", index: 1, .. }) => {}
            other => panic!("expected NonFinite observation, got {other:?}"),
        }
    }

    #[test]
    fn checked_reports_infinite_reward() {
        let mut env = Checked::new(Scripted::new(vec![0.0, 0.0], f64::NEG_INFINITY));
        env.reset(None).unwrap();
        assert_eq!(
            env.step(&[0.0; 3]),
            Err(EnvError::NonFinite { what: "reward", index: 0, value: f64::NEG_INFINITY })
        );
    }

    #[test]
    fn checked_refuses_bad_actions_before_the_env_sees_them() {
        let mut env = Checked::new(Scripted::new(vec![0.0, 0.0], 0.0));
        env.reset(None).unwrap();
        assert_eq!(env.step(&[0.0, 0.0]), Err(EnvError::ActionShape { expected: 3, got: 2 }));
        assert_eq!(
            env.step(&[0.0, f64::INFINITY, 0.0]),
            Err(EnvError::NonFinite { what: "action", index: 1, value: f64::INFINITY })
        );
        assert_eq!(env.inner().steps, 0, "inner env must not be stepped");
    }

    #[test]
    fn checked_reports_wrong_observation_length_as_malformed() {
        let mut env = Checked::new(Scripted::new(vec![0.0, 0.0, 0.0], 0.0));
        match env.reset(None) {
            Err(EnvError::Malformed(msg)) => assert!(msg.contains("length 3"), "{msg}"),
            other => panic!("expected a Malformed error, got {other:?}"),
        }
    }

    #[test]
    fn checked_works_on_boxed_dyn_env() {
        let boxed: Box<dyn Env> = Box::new(Scripted::new(vec![f64::NAN, 0.0], 0.0));
        let mut env = Checked::new(boxed);
        assert_eq!(env.id(), "Scripted-v0");
        assert!(matches!(env.reset(None), Err(EnvError::NonFinite { index: 0, .. })));
    }

    #[test]
    fn box_space_validation() {
        assert!(BoxSpace::new(vec![0.0], vec![1.0, 2.0]).is_err());
        assert!(BoxSpace::new(vec![1.0], vec![0.0]).is_err());
        assert!(BoxSpace::new(vec![f64::NAN], vec![0.0]).is_err());
        let s = BoxSpace::new(vec![f64::NEG_INFINITY], vec![f64::INFINITY]).unwrap();
        assert!(!s.is_bounded());
        assert!(BoxSpace::uniform(2, -2.0, 2.0).unwrap().is_bounded());
    }

    #[test]
    fn from_unit_hits_bounds_exactly_and_clamps() {
        let s = BoxSpace::new(vec![-2.0, 0.1, -0.4], vec![2.0, 0.7, 1.3]).unwrap();
        let mut out = [0.0; 3];
        s.from_unit(&[-1.0, -1.0, -1.0], &mut out);
        assert_eq!(out.to_vec(), s.low);
        s.from_unit(&[1.0, 1.0, 1.0], &mut out);
        assert_eq!(out.to_vec(), s.high);
        s.from_unit(&[0.0, 0.0, 0.0], &mut out);
        assert!((out[0] - 0.0).abs() < 1e-15);
        assert!((out[1] - 0.4).abs() < 1e-15);
        assert!((out[2] - 0.45).abs() < 1e-15);
        // Out-of-range actor outputs are clamped onto the bounds.
        s.from_unit(&[5.0, -7.0, 1.5], &mut out);
        assert_eq!(out, [2.0, 0.1, 1.3]);
        // NaN survives so that Checked can report it.
        s.from_unit(&[f32::NAN, 0.0, 0.0], &mut out);
        assert!(out[0].is_nan());
        assert!(!s.contains(&out));
    }

    #[test]
    fn unit_round_trip() {
        let s = BoxSpace::new(vec![-2.0, 0.1, -0.4, 3.0], vec![2.0, 0.7, 1.3, 3.0]).unwrap();
        let mut a = [0.0f64; 4];
        let mut back = [0.0f32; 4];
        for k in 0..=20 {
            let u = -1.0 + 0.1 * k as f32;
            let unit = [u, -u, 0.5 * u, u];
            s.from_unit(&unit, &mut a);
            assert!(s.contains(&a), "{a:?}");
            s.to_unit(&a, &mut back);
            for d in 0..3 {
                assert!((back[d] - unit[d]).abs() < 1e-6, "{back:?} vs {unit:?}");
            }
            // The degenerate dimension has one point and maps to the centre.
            assert_eq!(a[3], 3.0);
            assert_eq!(back[3], 0.0);
        }
        // to_unit clamps actions outside the box.
        s.to_unit(&[10.0, -10.0, 1.3, 3.0], &mut back);
        assert_eq!(back, [1.0, -1.0, 1.0, 0.0]);
    }

    #[test]
    fn contains_is_inclusive_and_checks_length() {
        let s = BoxSpace::uniform(2, -1.0, 1.0).unwrap();
        assert!(s.contains(&[-1.0, 1.0]));
        assert!(!s.contains(&[-1.0, 1.0 + 1e-12]));
        assert!(!s.contains(&[0.0]));
        assert!(!s.contains(&[0.0, f64::NAN]));
    }

    #[test]
    fn error_messages_name_the_problem() {
        let e = EnvError::ActionShape { expected: 3, got: 2 };
        assert!(e.to_string().contains("2") && e.to_string().contains("3"));
        let e = EnvError::NonFinite { what: "reward", index: 0, value: f64::NAN };
        assert!(e.to_string().contains("reward"));
        assert!(EnvError::NotReset.to_string().contains("reset"));
    }
}
