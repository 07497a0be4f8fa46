//! Pure-Rust environments: small, exactly known problems for testing the learner without Python.
//!
//! - [`Pendulum`]: gymnasium's `Pendulum-v1`, the standard smoke test for continuous control.
//! - [`Bandit`]: the x-armed bandit from the proof of the paper's Proposition 1, on which a
//!   Gaussian policy-gradient method stays at the local mode.
//! - [`CorrelatedBandit`]: a bandit whose good actions no product of independent per-dimension
//!   marginals can cover, which separates the autoregressive actor from the independent one.

pub mod bandit;
pub mod correlated;
pub mod pendulum;

pub use bandit::{Bandit, BanditConfig};
pub use correlated::{CorrelatedBandit, CorrelatedConfig};
pub use pendulum::{Pendulum, PendulumConfig};

use crate::env::{Checked, Env, EnvError};

/// The ids [`make`] knows.
pub const KNOWN_IDS: &[&str] = &["Pendulum-v1", "Bandit-v0", "BanditMirrored-v0", "CorrelatedBandit-v0"];

/// Builds a pure-Rust env by id with its default config, wrapped in [`Checked`] so that callers
/// get the same guarantees as for any external env.
pub fn make(id: &str) -> Result<Box<dyn Env>, EnvError> {
    let env: Box<dyn Env> = match id {
        "Pendulum-v1" => Box::new(Checked::new(Pendulum::new())),
        "Bandit-v0" => Box::new(Checked::new(Bandit::new(BanditConfig::default())?)),
        "BanditMirrored-v0" => Box::new(Checked::new(Bandit::new(BanditConfig::mirrored())?)),
        "CorrelatedBandit-v0" => Box::new(Checked::new(CorrelatedBandit::new(CorrelatedConfig::default())?)),
        _ => {
            return Err(EnvError::InvalidConfig(format!(
                "unknown environment id {id:?}; known pure-Rust ids: {}",
                KNOWN_IDS.join(", ")
            )))
        }
    };
    Ok(env)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_builds_every_known_id_and_the_id_matches() {
        for &id in KNOWN_IDS {
            let mut env = make(id).unwrap();
            assert_eq!(env.id(), id);
            let obs = env.reset(Some(3)).unwrap();
            assert_eq!(obs.len(), env.observation_space().dim());
            let a: Vec<f64> =
                env.action_space().low.iter().zip(&env.action_space().high).map(|(l, h)| 0.5 * (l + h)).collect();
            let s = env.step(&a).unwrap();
            assert!(s.reward.is_finite());
            assert!(env.observation_space().contains(&s.obs), "{id}: {:?}", s.obs);
        }
    }

    #[test]
    fn make_wraps_in_checked() {
        let mut env = make("Bandit-v0").unwrap();
        env.reset(None).unwrap();
        assert!(matches!(env.step(&[f64::NAN]), Err(EnvError::NonFinite { what: "action", .. })));
    }

    #[test]
    fn unknown_id_lists_known_ones() {
        let err = make("Hopper-v5").err().expect("unknown id must fail");
        let msg = err.to_string();
        assert!(msg.contains("Hopper-v5"), "{msg}");
        for id in KNOWN_IDS {
            assert!(msg.contains(id), "{msg}");
        }
    }
}
