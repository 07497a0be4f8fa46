//! The fused scalar head: per row, `out_act(act(pre) . w + b)` on the bands of the hidden layer's
//! product, so that the hidden activations of a single-output network are never stored unless
//! asked for (see `Mlp::scalar_head_from`).

use crate::activation::Activation;
use crate::mat::{retype, same_type};
use crate::scalar::Scalar;

/// Per row of `pres` (rows of `w.len()` pre-activations): `ys[r] = out_act(act(pre) . w + b)`,
/// `act(pre)` written into `kept`'s rows when `KEEP`. For f32 on a CPU with AVX-512 the 16-lane
/// form `head_rows_f32_avx512` runs (the same bits as `head_rows_body`).
pub fn head_rows<T: Scalar, const KEEP: bool>(
    acts: (Activation, Activation),
    pres: &[T],
    w: &[T],
    b: T,
    kept: &mut [T],
    ys: &mut [T],
) {
    if same_type::<T, f32>() {
        // SAFETY: T is f32.
        let (pres, w, b, kept, ys) = unsafe { (retype(pres), retype(w), retype(b), retype(kept), retype(ys)) };
        return head_rows_f32::<KEEP>(acts, pres, w, b, kept, ys);
    }
    head_rows_body::<T, KEEP>(acts, pres, w, b, kept, ys)
}

/// [`head_rows`] for f32.
fn head_rows_f32<const KEEP: bool>(
    acts: (Activation, Activation),
    pres: &[f32],
    w: &[f32],
    b: f32,
    kept: &mut [f32],
    ys: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::avx512() {
        // SAFETY: the CPU has AVX-512F (checked at run time).
        return unsafe { head_rows_f32_avx512::<KEEP>(acts, pres, w, b, kept, ys) };
    }
    head_rows_body::<f32, KEEP>(acts, pres, w, b, kept, ys)
}

/// [`head_rows_body`] on AVX-512 registers, written out: the compiler split the generic body's
/// 16 lanes into pieces of 1 and 2 (BENCHMARKS.md, tuning constants: `head_rows_f32_avx512`). Each
/// lane does what the body does to it (the tail's lanes are zeros, as the body pads them), so the
/// bits are the same.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn head_rows_f32_avx512<const KEEP: bool>(
    (act, out_act): (Activation, Activation),
    pres: &[f32],
    w: &[f32],
    b: f32,
    kept: &mut [f32],
    ys: &mut [f32],
) {
    use std::arch::x86_64::*;
    let width = w.len();
    assert!(pres.len() >= ys.len() * width && (!KEEP || kept.len() >= ys.len() * width));
    let zero = _mm512_setzero_ps();
    let slope = match act {
        Activation::LeakyRelu(s) => _mm512_set1_ps(s as f32),
        _ => zero,
    };
    let apply = |x: __m512| -> __m512 {
        match act {
            Activation::Identity => x,
            Activation::Relu => _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, zero), x),
            Activation::LeakyRelu(_) => _mm512_mask_mul_ps(x, _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, zero), x, slope),
            Activation::Tanh => {
                let mut v = [0.0f32; 16];
                // SAFETY: 16 f32 to and from a local array.
                unsafe { _mm512_storeu_ps(v.as_mut_ptr(), x) };
                for v in &mut v {
                    *v = crate::math::tanh_f32(*v);
                }
                // SAFETY: as above.
                unsafe { _mm512_loadu_ps(v.as_ptr()) }
            }
        }
    };
    for (r, y) in ys.iter_mut().enumerate() {
        let mut acc = zero;
        let mut j = 0;
        while j < width {
            let valid = (width - j).min(16);
            let mask = (u32::MAX >> (32 - valid)) as u16;
            // SAFETY: lanes j..j + valid of row r of pres, of w and of kept's row r (checked
            // above); masked lanes are neither read nor written.
            unsafe {
                let x = _mm512_maskz_loadu_ps(mask, pres.as_ptr().add(r * width + j));
                let wv = _mm512_maskz_loadu_ps(mask, w.as_ptr().add(j));
                let v = apply(x);
                if KEEP {
                    _mm512_mask_storeu_ps(kept.as_mut_ptr().add(r * width + j), mask, v);
                }
                acc = if cfg!(target_feature = "fma") {
                    _mm512_fmadd_ps(v, wv, acc)
                } else {
                    _mm512_add_ps(_mm512_mul_ps(v, wv), acc)
                };
            }
            j += 16;
        }
        let mut lanes = [0.0f32; 16];
        // SAFETY: 16 f32 into a local array.
        unsafe { _mm512_storeu_ps(lanes.as_mut_ptr(), acc) };
        *y = out_act.of(reduce_lanes(&mut lanes) + b);
    }
}

/// The fixed tree that adds up the 16 running sums of [`act_dot`].
#[inline(always)]
fn reduce_lanes<T: Scalar>(acc: &mut [T; 16]) -> T {
    let mut width = 16;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

#[inline(always)]
fn head_rows_body<T: Scalar, const KEEP: bool>(
    (act, out_act): (Activation, Activation),
    pres: &[T],
    w: &[T],
    b: T,
    kept: &mut [T],
    ys: &mut [T],
) {
    let width = w.len();
    crate::activation::with_elementwise!(act, a => {
        let f = |v| a.of(v);
        if KEEP {
            for ((y, pre), kept) in ys.iter_mut().zip(pres.chunks_exact(width)).zip(kept.chunks_exact_mut(width)) {
                *y = out_act.of(act_dot::<T, true>(f, pre, w, kept) + b);
            }
        } else {
            for (y, pre) in ys.iter_mut().zip(pres.chunks_exact(width)) {
                *y = out_act.of(act_dot::<T, false>(f, pre, w, &mut []) + b);
            }
        }
    })
}

/// `sum_j act(pre[j]) w[j]` in a fixed order (16 running sums of fused multiply-adds, the tail
/// zero-padded to 16, then a fixed tree), writing `act(pre[j])` into `kept` when `KEEP`: the
/// fused scalar head's dot product, the same bits in the training forward and in inference.
#[inline(always)]
fn act_dot<T: Scalar, const KEEP: bool>(f: impl Fn(T) -> T, pre: &[T], w: &[T], kept: &mut [T]) -> T {
    const LANES: usize = 16;
    let n = pre.len();
    let w = &w[..n];
    let full = n / LANES * LANES;
    let mut acc = [T::zero(); LANES];
    #[inline(always)]
    fn lanes<T: Scalar>(f: &impl Fn(T) -> T, p: &[T; LANES], wv: &[T; LANES], acc: &mut [T; LANES]) -> [T; LANES] {
        let mut v = [T::zero(); LANES];
        for l in 0..LANES {
            v[l] = f(p[l]);
        }
        for l in 0..LANES {
            acc[l] = crate::math::mul_add(v[l], wv[l], acc[l]);
        }
        v
    }
    let chunks = pre[..full].chunks_exact(LANES).zip(w[..full].chunks_exact(LANES));
    if KEEP {
        for ((p, wv), k) in chunks.zip(kept[..full].chunks_exact_mut(LANES)) {
            let k: &mut [T; LANES] = k.try_into().unwrap();
            *k = lanes(&f, p.try_into().unwrap(), wv.try_into().unwrap(), &mut acc);
        }
    } else {
        for (p, wv) in chunks {
            lanes(&f, p.try_into().unwrap(), wv.try_into().unwrap(), &mut acc);
        }
    }
    if full < n {
        let (mut p, mut wv) = ([T::zero(); LANES], [T::zero(); LANES]);
        p[..n - full].copy_from_slice(&pre[full..]);
        wv[..n - full].copy_from_slice(&w[full..]);
        let v = lanes(&f, &p, &wv, &mut acc);
        if KEEP {
            kept[full..n].copy_from_slice(&v[..n - full]);
        }
    }
    reduce_lanes(&mut acc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_head_rows_are_right_and_the_same_bits_on_avx512_as_on_the_baseline() {
        // Widths with and without a tail past the 16 lanes; every activation kind.
        for width in [300, 403, 16, 5] {
            let rows = 7;
            let v = |n: usize, seed: u64| -> Vec<f32> {
                crate::gradcheck::test_values(n, seed, -3.0, 3.0).into_iter().map(|x| x as f32).collect()
            };
            let (pres, w) = (v(rows * width, 1), v(width, 2));
            for act in [Activation::Identity, Activation::Relu, Activation::LEAKY, Activation::Tanh] {
                let acts = (act, Activation::Tanh);
                let run = |wide: bool, keep: bool| {
                    let (mut kept, mut ys) = (vec![0.0f32; rows * width], vec![0.0f32; rows]);
                    let kept_out: &mut [f32] = if keep { &mut kept } else { &mut [] };
                    #[cfg(target_arch = "x86_64")]
                    if wide {
                        // SAFETY: the caller checked avx512().
                        unsafe {
                            if keep {
                                head_rows_f32_avx512::<true>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                            } else {
                                head_rows_f32_avx512::<false>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                            }
                        }
                        return (kept, ys);
                    }
                    assert!(!wide);
                    if keep {
                        head_rows_body::<f32, true>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                    } else {
                        head_rows_body::<f32, false>(acts, &pres, &w, 0.25, kept_out, &mut ys)
                    }
                    (kept, ys)
                };
                let (kept, ys) = run(false, true);
                assert_eq!(run(false, false).1, ys, "{act:?}, width {width}: inference and training differ");
                for r in 0..rows {
                    let pre = &pres[r * width..(r + 1) * width];
                    let dot: f64 = pre.iter().zip(&w).map(|(&p, &w)| act.of(p as f64) * w as f64).sum();
                    let want = (dot + 0.25).tanh();
                    assert!((ys[r] as f64 - want).abs() < 1e-5, "{act:?}, width {width}, row {r}: {} vs {want}", ys[r]);
                    for (k, &p) in kept[r * width..(r + 1) * width].iter().zip(pre) {
                        assert!((*k as f64 - act.of(p as f64)).abs() < 1e-6, "{act:?}: kept activation");
                    }
                }
                #[cfg(target_arch = "x86_64")]
                if crate::avx512() {
                    for keep in [true, false] {
                        let (a, b) = (run(true, keep), run(false, keep));
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&a.0), bits(&b.0), "{act:?}, width {width}: kept bits");
                        assert_eq!(bits(&a.1), bits(&b.1), "{act:?}, width {width}: output bits");
                    }
                }
            }
        }
    }
}
