//! Vectorisable f32 exp, sigmoid and tanh.
//!
//! libm's scalar `tanhf`/`expf` took about 40% of a GRU-heavy iteration; these are straight-line
//! arithmetic (no calls, no branches), so the compiler vectorises the gate loops that use them.
//! Errors against f64 are checked in the tests below (a few ulp).

#![allow(clippy::excessive_precision)] // coefficients as published

/// `a * b + c`, fused (one rounding) where the target has FMA, which halves the instructions of
/// the polynomials below (without it, `mul_add` would call libm's software `fmaf`). Every
/// vector path of one build compiles the same choice, so they agree bit for bit.
#[inline(always)]
pub(crate) fn mul_add<T: num_traits::Float>(a: T, b: T, c: T) -> T {
    if cfg!(target_feature = "fma") {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// e^x for f32, Cephes-style: x = n ln2 + r with |r| <= ln2 / 2, a degree-6 polynomial for
/// e^r, and 2^n put into the exponent bits. Clamped to [-87, 88] (no denormals, no inf); NaN
/// stays NaN ([`clamp_keeping_nan`]).
///
/// n is rounded with the 1.5 * 2^23 trick and moved to the exponent with integer arithmetic,
/// so there is no float-to-int conversion (Rust's saturating `as` does not vectorise well).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const MAGIC: f32 = 12_582_912.0;
    let x = clamp_keeping_nan(x, -87.0, 88.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = mul_add(n, 2.121_944_4e-4, mul_add(n, -0.693_359_4, x));
    let r2 = r * r;
    let mut p = 1.987_569_1e-4f32;
    p = mul_add(p, r, 1.398_199_9e-3);
    p = mul_add(p, r, 8.333_452e-3);
    p = mul_add(p, r, 4.166_579_6e-2);
    p = mul_add(p, r, 1.666_666_5e-1);
    p = mul_add(p, r, 5.000_000_1e-1);
    let p = mul_add(p, r2, r) + 1.0;
    let n_int = t.to_bits().wrapping_sub(MAGIC.to_bits());
    let scale = f32::from_bits(n_int.wrapping_add(127) << 23);
    p * scale
}

/// `x` held to `[lo, hi]`, NaN kept NaN: `x.max(lo).min(hi)` (IEEE maxNum) would turn a NaN
/// into `lo`, so that a network whose weights had gone NaN still put out finite actions
/// (tanh(NaN) = -1) and its divergence went unseen. Two compare-selects, which vectorise as
/// max/min do (the same `maxps`/`minps`, without maxNum's NaN fix-up).
#[inline(always)]
fn clamp_keeping_nan(x: f32, lo: f32, hi: f32) -> f32 {
    let x = if x < lo { lo } else { x };
    if x > hi {
        hi
    } else {
        x
    }
}

/// 1 / (1 + e^-x).
#[inline(always)]
pub fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// tanh as a rational function of x (odd degree-13 numerator, degree-6 denominator, as in
/// Eigen), clamped where tanh is 1 in f32; NaN stays NaN.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let x = clamp_keeping_nan(x, -7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = -2.760_768_5e-16f32;
    p = mul_add(p, x2, 2.000_187_9e-13);
    p = mul_add(p, x2, -8.604_671_5e-11);
    p = mul_add(p, x2, 5.122_297e-8);
    p = mul_add(p, x2, 1.485_722_4e-5);
    p = mul_add(p, x2, 6.372_619_3e-4);
    p = mul_add(p, x2, 4.893_524_6e-3);
    p *= x;
    let mut q = 1.198_258_4e-6f32;
    q = mul_add(q, x2, 1.185_347_1e-4);
    q = mul_add(q, x2, 2.268_434_6e-3);
    q = mul_add(q, x2, 4.893_525_2e-3);
    p / q
}

/// cos(pi y) for f32, as the cosine embeddings use it (`y = i x`): y = n + r with n the nearest
/// integer and |r| <= 1/2, so cos(pi y) = (-1)^n cos(pi r), a polynomial in r^2 (Taylor to
/// degree 14; the first term left out is below 1e-10). The reduction of y is exact, where libm's
/// `cos(pi * i * x)` reduces the rounded `pi * i * x`; the rounding of `i * x` itself comes
/// before either. Straight-line code, so loops over it vectorise (libm's `cosf` took 3% of the
/// paper-preset iteration). For |y| < 2^22.
#[inline(always)]
pub fn cos_pi_f32(y: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let t = y + MAGIC;
    let n = t - MAGIC;
    let r = y - n;
    let u = r * r;
    let mut p = -1.046_381_049_248_456_5e-4f32;
    p = mul_add(p, u, 1.929_574_309_403_922e-3);
    p = mul_add(p, u, -2.580_689_139_001_405e-2);
    p = mul_add(p, u, 2.353_306_303_588_931_2e-1);
    p = mul_add(p, u, -1.335_262_768_854_589_3);
    p = mul_add(p, u, 4.058_712_126_416_768);
    p = mul_add(p, u, -4.934_802_200_544_679);
    p = mul_add(p, u, 1.0);
    // The parity of n is the lowest bit of t's mantissa; it flips the sign.
    f32::from_bits(p.to_bits() ^ (t.to_bits() << 31))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> impl Iterator<Item = f32> {
        (-200_000..=200_000).map(|i| i as f32 * 1e-4)
    }

    #[test]
    fn exp_is_accurate_to_a_few_ulp() {
        for x in grid().chain([-86.0, -50.0, 30.0, 87.5]) {
            let want = (x as f64).exp();
            let rel = ((exp_f32(x) as f64 - want) / want).abs();
            assert!(rel < 4e-7, "exp({x}): rel error {rel}");
        }
        assert!(exp_f32(-1000.0) >= 0.0 && exp_f32(-1000.0) < 1e-37);
        assert!(exp_f32(1000.0).is_finite());
    }

    #[test]
    fn sigmoid_and_tanh_are_accurate() {
        for x in grid() {
            let s = 1.0 / (1.0 + (-(x as f64)).exp());
            assert!((sigmoid_f32(x) as f64 - s).abs() < 2e-7, "sigmoid({x})");
            let t = (x as f64).tanh();
            let err = (tanh_f32(x) as f64 - t).abs();
            // Absolute error within 8 f32 ulp of 1, relative error tight near 0 (tanh x ~ x).
            assert!(err < 5e-7 && err <= 1e-6 * t.abs() + 3e-8, "tanh({x}): {err}");
        }
        assert_eq!(tanh_f32(50.0), 1.0f32.min(tanh_f32(50.0)));
        assert!((tanh_f32(-50.0) + 1.0).abs() < 1e-6 && tanh_f32(f32::MAX) <= 1.0);
    }

    #[test]
    fn nan_stays_nan_and_every_other_value_is_clamped_as_before() {
        for f in [exp_f32 as fn(f32) -> f32, sigmoid_f32, tanh_f32] {
            assert!(f(f32::NAN).is_nan() && f(-f32::NAN).is_nan());
        }
        // The earlier clamp, maxNum then minNum: it gives the same bits everywhere but at NaN,
        // so trials that never saw a NaN keep their numbers.
        #[allow(clippy::manual_clamp)]
        let before = |x: f32, lo: f32, hi: f32| x.max(lo).min(hi);
        let specials = [f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN, 0.0, -0.0, 87.9, -86.9, 7.9, -7.9];
        for x in grid().map(|x| x * 50.0).chain(specials) {
            for (lo, hi) in [(-87.0, 88.0), (-7.905_311, 7.905_311)] {
                assert_eq!(clamp_keeping_nan(x, lo, hi).to_bits(), before(x, lo, hi).to_bits(), "{x}");
            }
        }
    }

    #[test]
    fn cos_pi_is_accurate() {
        // The embeddings' arguments: i x with i up to a few hundred and x in [-1, 1] (or [0, 1]).
        let ys = grid()
            .map(|x| x * 1e-2)
            .chain((-300_000..=300_000).map(|i| i as f32 * 1e-3))
            .chain([0.5, -0.5, 1.0, 2.0, 3.0, 63.5, 64.0, 127.999]);
        for y in ys {
            let want = (std::f64::consts::PI * y as f64).cos();
            let err = (cos_pi_f32(y) as f64 - want).abs();
            assert!(err < 2e-7, "cos(pi {y}): got {}, want {want}, error {err}", cos_pi_f32(y));
        }
        assert_eq!(cos_pi_f32(0.0), 1.0);
        assert_eq!(cos_pi_f32(1.0), -1.0);
        assert_eq!(cos_pi_f32(-3.0), -1.0);
    }
}
