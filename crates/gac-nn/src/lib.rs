//! gac-nn: hand-rolled neural-network layers with explicit forward and backward passes.
//!
//! No autograd: every layer owns its parameters, their gradients and the caches its backward pass
//! needs, and every backward pass is checked against central finite differences in f64
//! ([`gradcheck`]). Every matrix product goes through one entry point, [`kernel::matmul`], so the
//! product kernel can change (faer, gemm, later bf16 tiles) without touching the layers.
//!
//! Conventions: batches are row-major `[rows, features]`; weights are stored as PyTorch stores them
//! (`[out, in]`), so safetensors files written here load into the equivalent PyTorch module.
//! This crate knows nothing of reinforcement learning.

pub mod activation;
pub mod adam;
pub mod bf16;
pub mod cosine;
pub mod error;
pub mod gradcheck;
pub mod gru;
pub mod io;
pub mod kernel;
pub mod linear;
pub mod mat;
pub mod math;
pub mod mlp;
pub mod par;
pub mod param;
pub mod scalar;
pub mod stored;

pub use activation::{Activation, ActivationLayer};
pub use adam::{clip_grad_norm, clip_grad_norm_joint, hard_copy, polyak_update, Adam, AdamConfig};
pub use cosine::CosineEmbedding;
pub use error::NnError;
pub use gru::{Gru, GruCache, Projection, StepScratch};
pub use linear::Linear;
pub use mat::{MatMut, MatRef};
pub use mlp::{Mlp, MlpScratch};
pub use param::{Module, Param};
pub use scalar::Scalar;
pub use stored::{RowStore, RowWriter};

/// Whether a forward pass keeps what the backward pass needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Cache inputs and intermediate values for a later `backward`.
    Train,
    /// Cache nothing; `backward` after an inference forward is a logic error.
    Infer,
}

/// Whether element-wise loops may run on 16 lanes (the GRU gates, the scalar heads): the build's
/// baseline is AVX2, and those loops are bound by arithmetic once their inputs come from the
/// products' bands.
#[cfg(target_arch = "x86_64")]
pub(crate) fn avx512() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| std::is_x86_feature_detected!("avx512f"))
}

/// Grows `buf` to at least `len` elements without shrinking, so steady-state calls never allocate.
#[inline]
pub(crate) fn ensure_len<T: Copy + Default>(buf: &mut Vec<T>, len: usize) {
    if buf.len() < len {
        buf.resize(len, T::default());
    }
}
