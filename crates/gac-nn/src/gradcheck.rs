//! Central finite differences in f64, to prove analytical backward passes.

/// The largest relative error between an analytical gradient and central differences of `loss`
/// at `x`, over the coordinates in `coords` (all when `None`).
///
/// Relative error is `|a - n| / max(|a|, |n|, floor)`; the floor (1e-4 by default in
/// [`check`]) keeps coordinates whose true gradient is ~0 from dividing rounding noise by ~0.
pub fn max_relative_error(
    loss: &mut dyn FnMut(&[f64]) -> f64,
    x: &[f64],
    analytical: &[f64],
    h: f64,
    floor: f64,
    coords: Option<&[usize]>,
) -> (f64, usize) {
    assert_eq!(x.len(), analytical.len(), "gradcheck: gradient length");
    let mut point = x.to_vec();
    let all: Vec<usize>;
    let coords = match coords {
        Some(c) => c,
        None => {
            all = (0..x.len()).collect();
            &all
        }
    };
    let mut worst = (0.0, 0);
    for &i in coords {
        let orig = point[i];
        let mut central = |step: f64| {
            point[i] = orig + step;
            let plus = loss(&point);
            point[i] = orig - step;
            let minus = loss(&point);
            point[i] = orig;
            (plus - minus) / (2.0 * step)
        };
        // Richardson extrapolation of two central differences: O(h^4) truncation error, so
        // high-frequency features (cos(6 pi x)) do not need a step small enough to hit rounding.
        let coarse = central(h);
        let fine = central(h / 2.0);
        let numerical = (4.0 * fine - coarse) / 3.0;
        let a = analytical[i];
        let err = (a - numerical).abs() / a.abs().max(numerical.abs()).max(floor);
        if err > worst.0 {
            worst = (err, i);
        }
    }
    worst
}

/// [`max_relative_error`] with h = 1e-4 and floor 1e-4; panics naming the worst coordinate if
/// the error exceeds `tol`.
#[track_caller]
pub fn check(what: &str, loss: &mut dyn FnMut(&[f64]) -> f64, x: &[f64], analytical: &[f64], tol: f64) {
    let (err, i) = max_relative_error(loss, x, analytical, 1e-4, 1e-4, None);
    assert!(err < tol, "{what}: max relative error {err:.3e} at coordinate {i} (analytical {})", analytical[i]);
}

/// Deterministic pseudo-random numbers in [lo, hi) for tests (no generator state to thread through).
pub fn test_values(n: usize, seed: u64, lo: f64, hi: f64) -> Vec<f64> {
    let mut s = seed ^ 0x9E37_79B9_7F4A_7C15;
    (0..n)
        .map(|_| {
            // splitmix64
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect()
}
