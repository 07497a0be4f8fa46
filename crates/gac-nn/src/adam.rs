//! Adam exactly as `torch.optim.Adam`, `clip_grad_norm_`, and target-network updates.
//!
//! All of them work on flat parameter and gradient slices; a [`Module`] only supplies them in
//! its fixed visiting order.

use crate::par;
use crate::param::{Module, Param};
use crate::scalar::Scalar;

/// Adam's hyper-parameters, with PyTorch's defaults for all but the learning rate.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl AdamConfig {
    pub fn with_lr(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// `torch.optim.Adam` without weight decay or amsgrad: bias-corrected moments, and eps added
/// after the square root of the corrected second moment.
#[derive(Clone, Debug)]
pub struct Adam<T> {
    pub config: AdamConfig,
    /// Number of steps taken (PyTorch's `state["step"]`).
    pub step: u64,
    /// First and second moments, one pair per parameter tensor in the module's visiting order.
    pub exp_avg: Vec<Vec<T>>,
    pub exp_avg_sq: Vec<Vec<T>>,
}

impl<T: Scalar> Adam<T> {
    pub fn new(config: AdamConfig) -> Self {
        assert!(
            config.lr.is_finite() && config.lr >= 0.0,
            "Adam: learning rate must be finite and >= 0, got {}",
            config.lr
        );
        Self { config, step: 0, exp_avg: Vec::new(), exp_avg_sq: Vec::new() }
    }

    /// Zeroed moments shaped like `module`'s parameters.
    pub fn for_module(config: AdamConfig, module: &dyn Module<T>) -> Self {
        let mut adam = Self::new(config);
        module.visit_params(&mut |p| {
            adam.exp_avg.push(vec![T::zero(); p.len()]);
            adam.exp_avg_sq.push(vec![T::zero(); p.len()]);
        });
        adam
    }

    /// One step on every parameter of `module` from its accumulated gradients.
    pub fn step(&mut self, module: &mut dyn Module<T>) {
        self.step += 1;
        let mut index = 0;
        let (exp_avg, exp_avg_sq, config, step) = (&mut self.exp_avg, &mut self.exp_avg_sq, self.config, self.step);
        module.visit_params_mut(&mut |p: &mut Param<T>| {
            if index == exp_avg.len() {
                exp_avg.push(vec![T::zero(); p.len()]);
                exp_avg_sq.push(vec![T::zero(); p.len()]);
            }
            assert_eq!(exp_avg[index].len(), p.len(), "Adam: state of tensor {} has the wrong size", p.name);
            adam_update(&config, step, &mut p.value, &p.grad, &mut exp_avg[index], &mut exp_avg_sq[index]);
            index += 1;
        });
    }
}

/// One Adam update of a flat slice, as PyTorch computes it (step counted from 1).
pub fn adam_update<T: Scalar>(config: &AdamConfig, step: u64, value: &mut [T], grad: &[T], m: &mut [T], v: &mut [T]) {
    let (b1, b2) = (config.beta1, config.beta2);
    let bias1 = 1.0 - b1.powi(step as i32);
    let bias2_sqrt = (1.0 - b2.powi(step as i32)).sqrt();
    let step_size = T::of(config.lr / bias1);
    let (one_minus_b1, b2_t, one_minus_b2) = (T::of(1.0 - b1), T::of(b2), T::of(1.0 - b2));
    let (inv_bias2_sqrt, eps) = (T::of(1.0 / bias2_sqrt), T::of(config.eps));
    let len = value.len();
    assert!(grad.len() == len && m.len() == len && v.len() == len, "adam_update: slices differ in length");
    // Element-wise, so the parts compute the bits of one loop whatever the thread count.
    let parts = par::parts(len, ADAM_ELEMENT_WORK);
    let slices = par::split_rows(value, 1, len, parts)
        .zip(par::split_rows(m, 1, len, parts))
        .zip(par::split_rows(v, 1, len, parts))
        .enumerate();
    par::run(slices, |(i, ((value, m), v))| {
        let grad = &grad[par::part_rows(len, parts, i)];
        for (((p, &g), m), v) in value.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
            // PyTorch: exp_avg.lerp_(grad, 1 - beta1); exp_avg_sq.mul_(beta2).addcmul_(grad, grad, 1 - beta2)
            *m += (g - *m) * one_minus_b1;
            *v = *v * b2_t + g * g * one_minus_b2;
            let denom = v.sqrt() * inv_bias2_sqrt + eps;
            *p -= step_size * *m / denom;
        }
    });
}

/// The work of one Adam element in [`par::parts`]' units (simple element updates): a square
/// root and a division besides the moments.
const ADAM_ELEMENT_WORK: usize = 8;

/// The sum of squares of `g` in f64: up to [`NORM_CHUNKS`] chunks of a size that depends on
/// `g.len()` alone, each summed in 8 running sums and a fixed tree (a loop the compiler
/// vectorises), the chunks on the product threads and their sums added in order. So the order
/// of every addition is the same whatever the thread count. One running sum over the whole
/// tensor, on one thread, waited on every addition's latency: about 2 ms a paper-preset
/// iteration for the actor's gradients (BENCHMARKS.md, tuning constants: `NORM_CHUNKS`).
fn sum_of_squares<T: Scalar>(g: &[T]) -> f64 {
    let chunk = g.len().div_ceil(NORM_CHUNKS).next_multiple_of(8).max(8);
    let n = g.len().div_ceil(chunk);
    let mut sums = [0.0f64; NORM_CHUNKS];
    let parts = par::parts(n, chunk);
    let states = par::split_rows(&mut sums[..n], 1, n, parts).enumerate();
    par::run(states, |(i, out)| {
        for (c, s) in par::part_rows(n, parts, i).zip(out) {
            *s = chunk_sum_of_squares(&g[c * chunk..((c + 1) * chunk).min(g.len())]);
        }
    });
    sums[..n].iter().sum()
}

/// At most this many chunks in [`sum_of_squares`].
const NORM_CHUNKS: usize = 64;

fn chunk_sum_of_squares<T: Scalar>(g: &[T]) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0.0f64; LANES];
    let chunks = g.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        let c: &[T; LANES] = c.try_into().unwrap();
        for l in 0..LANES {
            let x = c[l].as_f64();
            acc[l] += x * x;
        }
    }
    let mut sum = ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]));
    for &x in rest {
        sum += x.as_f64() * x.as_f64();
    }
    sum
}

/// `torch.nn.utils.clip_grad_norm_`: scales all gradients by `max_norm / (norm + 1e-6)` when
/// that is below 1, and returns the total L2 norm before clipping (NaN if a gradient is).
pub fn clip_grad_norm<T: Scalar>(module: &mut dyn Module<T>, max_norm: f64) -> f64 {
    clip_grad_norm_joint(&mut [module], max_norm)
}

/// [`clip_grad_norm`] over several modules' parameters as one set, by their joint norm, as
/// PyTorch's does for one optimiser's parameters spread over several networks.
pub fn clip_grad_norm_joint<T: Scalar>(modules: &mut [&mut dyn Module<T>], max_norm: f64) -> f64 {
    let mut sum_sq = 0.0f64;
    for module in modules.iter() {
        module.visit_params(&mut |p| {
            sum_sq += sum_of_squares(&p.grad);
        });
    }
    let norm = sum_sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        let c = T::of(coef);
        for module in modules.iter_mut() {
            module.visit_params_mut(&mut |p| {
                let len = p.grad.len();
                par::for_rows(&mut p.grad, 1, len, 1, |_, g| g.iter_mut().for_each(|g| *g *= c));
            });
        }
    }
    norm
}

/// Polyak averaging, `target = (1 - tau) * target + tau * source`, over two identical networks.
pub fn polyak_update<T: Scalar>(target: &mut dyn Module<T>, source: &dyn Module<T>, tau: f64) {
    let (keep, take) = (T::of(1.0 - tau), T::of(tau));
    zip_values(target, source, "polyak_update", &mut |t, s| {
        let len = t.len();
        par::for_rows(t, 1, len, 2, |rows, t| {
            for (t, &s) in t.iter_mut().zip(&s[rows]) {
                *t = *t * keep + s * take;
            }
        });
    });
}

/// Copies every parameter of `source` into `target` (the hard update at the start of training).
pub fn hard_copy<T: Scalar>(target: &mut dyn Module<T>, source: &dyn Module<T>) {
    zip_values(target, source, "hard_copy", &mut |t, s| t.copy_from_slice(s));
}

fn zip_values<T: Scalar>(
    target: &mut dyn Module<T>,
    source: &dyn Module<T>,
    what: &str,
    f: &mut dyn FnMut(&mut [T], &[T]),
) {
    let mut sources: Vec<&[T]> = Vec::new();
    source.visit_params(&mut |p| sources.push(&p.value));
    let mut index = 0;
    target.visit_params_mut(&mut |p| {
        let s = sources.get(index).unwrap_or_else(|| panic!("{what}: source lacks tensor {}", p.name));
        assert_eq!(s.len(), p.len(), "{what}: tensor {} differs in size", p.name);
        f(&mut p.value, s);
        index += 1;
    });
    assert_eq!(index, sources.len(), "{what}: networks differ in tensor count");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gradient_norm_is_right_and_the_same_for_any_thread_count() {
        for len in [0, 1, 7, 8, 9, 100, 4097, 1_000_003] {
            let g: Vec<f32> = crate::gradcheck::test_values(len, 3, -2.0, 2.0).into_iter().map(|x| x as f32).collect();
            let want: f64 = g.iter().map(|&x| x as f64 * x as f64).sum();
            let one = crate::par::with_threads(1, || sum_of_squares(&g));
            let two = crate::par::with_threads(2, || sum_of_squares(&g));
            assert_eq!(one.to_bits(), two.to_bits(), "len {len}: 1 and 2 threads differ");
            assert!((one - want).abs() <= 1e-12 * want.max(1.0), "len {len}: {one} vs {want}");
        }
    }
}
