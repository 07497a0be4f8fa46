//! gac: the Generative Actor Critic (Tessler, Tennenholtz, Mannor, "Distributional Policy
//! Optimization", NeurIPS 2019) in Rust.
//!
//! This facade re-exports the workspace crates: [`nn`] (networks, gradients, Adam; no RL) and
//! [`core`] (the algorithm; no Python).
pub use gac_core as core;
pub use gac_nn as nn;
