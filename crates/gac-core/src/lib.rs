//! gac-core: the Generative Actor Critic algorithm. Knows nothing of Python.
pub mod actor;
pub mod agent;
pub mod config;
pub mod env;
pub mod envs;
pub mod replay;
pub mod rng;
