//! gac-core: the Generative Actor Critic algorithm. Knows nothing of Python.
pub mod env;
pub mod envs;
pub mod replay;
