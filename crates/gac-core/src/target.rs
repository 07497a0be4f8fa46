//! The target distribution over kept candidates and the weighted quantile loss (paper eq. 3).

use gac_nn::Scalar;

use crate::config::{TargetDistribution, WeightNormalization};

/// Weights of the kept candidates (those with positive advantage `adv = Q' - v'`).
///
/// `row_state[r]` is candidate `r`'s state. With [`WeightNormalization::PerState`] each
/// state's weights sum to one, so every state with a kept candidate contributes a distribution;
/// with `Batch` all weights sum to one. `reference_quirks` reproduces the authors' code, where
/// linear and Boltzmann weights are normalised over a size-1 axis and so are all 1.
pub fn candidate_weights(
    target: TargetDistribution,
    normalization: WeightNormalization,
    reference_quirks: bool,
    adv: &[f64],
    row_state: &[usize],
    n_states: usize,
    out: &mut Vec<f64>,
) {
    out.clear();
    out.resize(adv.len(), 0.0);
    if reference_quirks && matches!(target, TargetDistribution::Linear | TargetDistribution::Boltzmann { .. }) {
        out.fill(1.0);
        return;
    }
    // Boltzmann weights are shifted by the largest advantage of their group before exp, which
    // the normalisation cancels exactly and which keeps exp from overflowing.
    let group = |r: usize| match normalization {
        WeightNormalization::PerState => row_state[r],
        WeightNormalization::Batch => 0,
    };
    let groups = match normalization {
        WeightNormalization::PerState => n_states,
        WeightNormalization::Batch => 1,
    };
    let mut max_adv = vec![f64::NEG_INFINITY; groups];
    for (r, &a) in adv.iter().enumerate() {
        max_adv[group(r)] = max_adv[group(r)].max(a);
    }
    for (r, (w, &a)) in out.iter_mut().zip(adv).enumerate() {
        *w = match target {
            TargetDistribution::Linear => a,
            TargetDistribution::Boltzmann { temperature } => ((a - max_adv[group(r)]) / temperature).exp(),
            TargetDistribution::ExpClipped { clip } => a.exp().min(clip),
            TargetDistribution::Uniform => 1.0,
        };
    }
    let mut sums = vec![0.0; groups];
    for (r, &w) in out.iter().enumerate() {
        sums[group(r)] += w;
    }
    for (r, w) in out.iter_mut().enumerate() {
        let s = sums[group(r)];
        *w = if s > 0.0 { *w / s } else { 0.0 };
    }
}

/// The weighted Huber quantile loss, `sum_r w_r sum_d rho^kappa_{tau_rd}(target_rd - pred_rd)`
/// divided by `normalizer`, where `rho^kappa_tau(u) = |tau - 1{u < 0}| * huber_kappa(u) / kappa`.
/// Writes `d loss / d pred` into `dpred` and returns the loss.
#[allow(clippy::too_many_arguments)]
pub fn quantile_huber_loss<T: Scalar>(
    pred: &[T],
    target: &[T],
    taus: &[T],
    weights: &[f64],
    dims: usize,
    kappa: f64,
    normalizer: f64,
    dpred: &mut [T],
) -> f64 {
    let rows = weights.len();
    assert!(
        pred.len() >= rows * dims
            && target.len() >= rows * dims
            && taus.len() >= rows * dims
            && dpred.len() >= rows * dims
    );
    let mut loss = 0.0;
    for r in 0..rows {
        let scale = weights[r] / normalizer;
        for d in 0..dims {
            let i = r * dims + d;
            let u = target[i].as_f64() - pred[i].as_f64();
            let tau = taus[i].as_f64();
            let level = (tau - if u < 0.0 { 1.0 } else { 0.0 }).abs();
            let (huber, dhuber) =
                if u.abs() <= kappa { (0.5 * u * u, u) } else { (kappa * (u.abs() - 0.5 * kappa), kappa * u.signum()) };
            loss += scale * level * huber / kappa;
            // d u / d pred = -1
            dpred[i] = T::of(-scale * level * dhuber / kappa);
        }
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_normalise_per_state_and_per_batch() {
        let adv = [1.0, 3.0, 2.0, 0.5];
        let rows = [0, 0, 1, 2];
        let mut w = Vec::new();
        candidate_weights(TargetDistribution::Linear, WeightNormalization::PerState, false, &adv, &rows, 3, &mut w);
        assert_eq!(w, vec![0.25, 0.75, 1.0, 1.0]);
        candidate_weights(TargetDistribution::Linear, WeightNormalization::Batch, false, &adv, &rows, 3, &mut w);
        let total: f64 = adv.iter().sum();
        for (a, b) in w.iter().zip(adv.iter().map(|a| a / total)) {
            assert!((a - b).abs() < 1e-15);
        }
        candidate_weights(
            TargetDistribution::Boltzmann { temperature: 0.5 },
            WeightNormalization::PerState,
            false,
            &adv,
            &rows,
            3,
            &mut w,
        );
        let e = (2.0f64 / 0.5).exp();
        assert!((w[0] - 1.0 / (1.0 + e)).abs() < 1e-12 && (w[1] - e / (1.0 + e)).abs() < 1e-12);
        // Large advantages do not overflow.
        candidate_weights(
            TargetDistribution::Boltzmann { temperature: 1e-3 },
            WeightNormalization::PerState,
            false,
            &[1000.0, 1001.0],
            &[0, 0],
            1,
            &mut w,
        );
        assert!(w.iter().all(|x| x.is_finite()) && (w[1] - 1.0).abs() < 1e-12);
        candidate_weights(
            TargetDistribution::ExpClipped { clip: 20.0 },
            WeightNormalization::PerState,
            false,
            &[1.0, 10.0],
            &[0, 0],
            1,
            &mut w,
        );
        let e1 = 1f64.exp();
        assert!((w[0] - e1 / (e1 + 20.0)).abs() < 1e-12, "clipped at 20: {w:?}");
        candidate_weights(TargetDistribution::Uniform, WeightNormalization::PerState, false, &adv, &rows, 3, &mut w);
        assert_eq!(w, vec![0.5, 0.5, 1.0, 1.0]);
        candidate_weights(TargetDistribution::Linear, WeightNormalization::PerState, true, &adv, &rows, 3, &mut w);
        assert_eq!(w, vec![1.0; 4], "the reference quirk collapses linear weights to 1");
    }

    #[test]
    fn quantile_loss_values_and_gradient() {
        // One candidate, two dims: u = 0.5 (quadratic branch) and u = -2 (linear branch).
        let pred = [0.0f64, 1.0];
        let target = [0.5f64, -1.0];
        let taus = [0.25f64, 0.9];
        let mut d = [0.0; 2];
        let loss = quantile_huber_loss(&pred, &target, &taus, &[2.0], 2, 1.0, 4.0, &mut d);
        let want = 0.5 * (0.25 * 0.125 + (0.9f64 - 1.0).abs() * 1.5);
        assert!((loss - want).abs() < 1e-15, "{loss} vs {want}");
        assert!((d[0] - (-0.5 * 0.25 * 0.5)).abs() < 1e-15);
        assert!((d[1] - 0.5 * 0.1).abs() < 1e-15);
        // The minimiser of the expected loss is the tau-quantile: check on a discrete target.
        let samples = [0.0, 1.0, 2.0, 3.0, 10.0];
        let best = (0..=1000)
            .map(|i| i as f64 * 0.01)
            .min_by(|a, b| {
                let l = |p: f64| {
                    samples
                        .iter()
                        .map(|&s| {
                            let mut g = [0.0];
                            quantile_huber_loss(&[p], &[s], &[0.7], &[1.0], 1, 0.01, 1.0, &mut g)
                        })
                        .sum::<f64>()
                };
                l(*a).partial_cmp(&l(*b)).unwrap()
            })
            .unwrap();
        assert!((2.0..=3.0).contains(&best), "0.7-quantile of {samples:?} lies in [2, 3], got {best}");
    }
}
