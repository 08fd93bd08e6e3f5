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

/// In-place tanh.
pub fn tanh(x: &mut [f32]) {
    for v in x {
        *v = v.tanh();
    }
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
