//! Plain f32 kernels, written so the compiler vectorises their inner loops (contiguous,
//! bounds known outside the loop). No allocation: callers pass every buffer.

/// `out = W x + b`, `W` row-major `[out][in]`.
pub fn linear(w: &[f32], b: &[f32], x: &[f32], out: &mut [f32]) {
    let n_in = x.len();
    for (o, (row, bias)) in out.iter_mut().zip(w.chunks_exact(n_in).zip(b)) {
        // Eight partial sums break the dependency chain so the loop vectorises.
        let mut acc = [0.0f32; 8];
        let mut rc = row.chunks_exact(8);
        let mut xc = x.chunks_exact(8);
        for (r8, x8) in (&mut rc).zip(&mut xc) {
            for k in 0..8 {
                acc[k] += r8[k] * x8[k];
            }
        }
        let mut s: f32 = acc.iter().sum();
        for (r, xv) in rc.remainder().iter().zip(xc.remainder()) {
            s += r * xv;
        }
        *o = s + bias;
    }
}

/// 2-D convolution, stride 1, zero padding `k / 2` ("same"), input `[c_in][h][w]`, weights
/// `[c_out][c_in][k][k]`, output `[c_out][h][w]`.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_same(
    w: &[f32],
    b: &[f32],
    input: &[f32],
    c_in: usize,
    h: usize,
    wd: usize,
    k: usize,
    out: &mut [f32],
) {
    let c_out = b.len();
    let p = k / 2;
    let plane = h * wd;
    for oc in 0..c_out {
        let o = &mut out[oc * plane..(oc + 1) * plane];
        o.fill(b[oc]);
        for ic in 0..c_in {
            let inp = &input[ic * plane..(ic + 1) * plane];
            for ky in 0..k {
                for kx in 0..k {
                    let wv = w[((oc * c_in + ic) * k + ky) * k + kx];
                    // Output rows y whose input row y + ky - p exists.
                    let y0 = p.saturating_sub(ky);
                    let y1 = (h + p).saturating_sub(ky).min(h);
                    let x0 = p.saturating_sub(kx);
                    let x1 = (wd + p).saturating_sub(kx).min(wd);
                    if x0 >= x1 {
                        continue;
                    }
                    for y in y0..y1 {
                        let iy = y + ky - p;
                        let orow = &mut o[y * wd + x0..y * wd + x1];
                        let irow = &inp[iy * wd + x0 + kx - p..iy * wd + x1 + kx - p];
                        for (ov, iv) in orow.iter_mut().zip(irow) {
                            *ov += wv * iv;
                        }
                    }
                }
            }
        }
    }
}

/// 1-D convolution, stride 1, zero padding `k / 2`, input `[c_in][n]`, weights
/// `[c_out][c_in][k]`, output `[c_out][n]`.
pub fn conv1d_same(
    w: &[f32],
    b: &[f32],
    input: &[f32],
    c_in: usize,
    n: usize,
    k: usize,
    out: &mut [f32],
) {
    let c_out = b.len();
    let p = k / 2;
    for oc in 0..c_out {
        let o = &mut out[oc * n..(oc + 1) * n];
        o.fill(b[oc]);
        for ic in 0..c_in {
            let inp = &input[ic * n..(ic + 1) * n];
            for kx in 0..k {
                let wv = w[(oc * c_in + ic) * k + kx];
                let x0 = p.saturating_sub(kx);
                let x1 = (n + p).saturating_sub(kx).min(n);
                if x0 >= x1 {
                    continue;
                }
                for (ov, iv) in o[x0..x1].iter_mut().zip(&inp[x0 + kx - p..x1 + kx - p]) {
                    *ov += wv * iv;
                }
            }
        }
    }
}

/// 2 x 2 max-pool, stride 2 (odd edges dropped), `[c][h][w]` -> `[c][h/2][w/2]`.
pub fn maxpool2d(input: &[f32], c: usize, h: usize, w: usize, out: &mut [f32]) {
    let (oh, ow) = (h / 2, w / 2);
    for ch in 0..c {
        let i = &input[ch * h * w..];
        for y in 0..oh {
            for x in 0..ow {
                let a = i[(2 * y) * w + 2 * x];
                let b = i[(2 * y) * w + 2 * x + 1];
                let cc = i[(2 * y + 1) * w + 2 * x];
                let d = i[(2 * y + 1) * w + 2 * x + 1];
                out[(ch * oh + y) * ow + x] = a.max(b).max(cc.max(d));
            }
        }
    }
}

/// Max-pool by 2 along a 1-D signal, `[c][n]` -> `[c][n/2]`.
pub fn maxpool1d(input: &[f32], c: usize, n: usize, out: &mut [f32]) {
    let on = n / 2;
    for ch in 0..c {
        for x in 0..on {
            out[ch * on + x] = input[ch * n + 2 * x].max(input[ch * n + 2 * x + 1]);
        }
    }
}

/// In-place LeakyReLU.
pub fn leaky_relu(x: &mut [f32], slope: f32) {
    for v in x {
        *v = if *v >= 0.0 { *v } else { *v * slope };
    }
}

/// In-place tanh ([`tanh_f32`]); 8 lanes at a time where the CPU has AVX2.
pub fn tanh(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features `tanh_avx2` is compiled for (checked just above).
        unsafe { tanh_avx2(x) };
        return;
    }
    tanh_portable(x);
}

#[inline(always)]
fn tanh_portable(x: &mut [f32]) {
    for v in x {
        *v = tanh_f32(*v);
    }
}

/// The same loop, compiled for AVX2 (the baseline x86-64 target has only 4-lane SSE2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_avx2(x: &mut [f32]) {
    tanh_portable(x);
}

/// tanh as a rational function of odd degree 13 over even degree 6, within a few f32 ulps
/// of `f32::tanh` (checked by a test). Written without branches or calls so loops over it
/// vectorise: `f32::tanh` calls libm per element, which made tanh the largest cost of a
/// training update. The flying and the training forward passes both use it.
#[inline]
pub fn tanh_f32(x: f32) -> f32 {
    // Beyond this, tanh rounds to +-1 in f32.
    const CLAMP: f32 = 7.905_311;
    const A: [f32; 7] = [
        4.893_524_6e-3,
        6.372_619_3e-4,
        1.485_722_4e-5,
        5.122_297e-8,
        -8.604_672e-11,
        2.000_188e-13,
        -2.760_768_5e-16,
    ];
    const B: [f32; 4] = [4.893_525e-3, 2.268_434_7e-3, 1.185_347_1e-4, 1.198_258_4e-6];
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = A[6];
    let p = p * x2 + A[5];
    let p = p * x2 + A[4];
    let p = p * x2 + A[3];
    let p = p * x2 + A[2];
    let p = p * x2 + A[1];
    let p = p * x2 + A[0];
    let q = B[3];
    let q = q * x2 + B[2];
    let q = q * x2 + B[1];
    let q = q * x2 + B[0];
    x * p / q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv2d_identity_and_edges() {
        // 3x3 kernel with only the centre tap is the identity.
        let mut w = [0.0f32; 9];
        w[4] = 1.0;
        let input: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let mut out = vec![0.0; 12];
        conv2d_same(&w, &[0.5], &input, 1, 3, 4, 3, &mut out);
        for (o, i) in out.iter().zip(&input) {
            assert_eq!(*o, i + 0.5);
        }
        // Top-left tap reads the pixel up-left; zero outside.
        let mut w = [0.0f32; 9];
        w[0] = 1.0;
        conv2d_same(&w, &[0.0], &input, 1, 3, 4, 3, &mut out);
        assert_eq!(out[0], 0.0);
        assert_eq!(out[5], input[0]);
    }

    #[test]
    fn tanh_is_within_a_few_ulps() {
        let mut worst = 0.0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((tanh_f32(x) - x.tanh()).abs());
        }
        for x in [-1e30f32, -20.0, 20.0, 1e30, 1e-30, -1e-30, 0.0] {
            assert!((tanh_f32(x) - x.tanh()).abs() < 1e-6, "{x}");
        }
        assert!(worst < 5e-7, "largest difference {worst}");
        assert!(tanh_f32(f32::NAN).is_nan());
    }

    #[test]
    fn linear_matches_naive() {
        let (n_in, n_out) = (19, 5);
        let w: Vec<f32> = (0..n_in * n_out)
            .map(|i| ((i * 7) % 11) as f32 - 5.0)
            .collect();
        let b: Vec<f32> = (0..n_out).map(|i| i as f32).collect();
        let x: Vec<f32> = (0..n_in).map(|i| (i as f32).sin()).collect();
        let mut out = vec![0.0; n_out];
        linear(&w, &b, &x, &mut out);
        for o in 0..n_out {
            let naive: f32 = (0..n_in).map(|i| w[o * n_in + i] * x[i]).sum::<f32>() + b[o];
            assert!((out[o] - naive).abs() < 1e-4);
        }
    }
}
