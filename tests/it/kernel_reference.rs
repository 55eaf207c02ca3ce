//! Kernels against independent references: naive direct convolutions, matrixmultiply, hand-computed sampling
//! values, PyTorch's resize rules and brute-force pooling.

use crate::common::*;
use go_n3rdet::Tensor;
use go_n3rdet::kernels::conv::{
    ConvGeom, conv_backward_data, conv_backward_weight, conv_forward, conv_forward_epilogue,
    runs_broadcast, runs_direct, set_thread_broadcast_conv, set_thread_direct_conv,
    set_thread_im2col_budget,
};
use go_n3rdet::kernels::gemm::Kernel;
use go_n3rdet::kernels::gemm::{RowEpilogue, gemm, gemm_into_strided, gemm_matrixmultiply};

/// Every tap of a conv over x of shape `xs` that falls inside x: `f(b, c, q, r, xi)` for item b, input channel c,
/// output position q (row-major over the output's D x H x W), kernel offset r (row-major over k) and input
/// index xi. Returns the output's spatial size.
fn for_each_tap(
    xs: [usize; 5],
    k: [usize; 3],
    s: [usize; 3],
    p: [usize; 3],
    mut f: impl FnMut(usize, usize, usize, usize, usize),
) -> [usize; 3] {
    let [n, ci, d, h, wd] = xs;
    let out = [0, 1, 2].map(|i| (xs[i + 2] + 2 * p[i] - k[i]) / s[i] + 1);
    let [od, oh, ow] = out;
    for b in 0..n {
        for c in 0..ci {
            for q in 0..od * oh * ow {
                let o = [q / (oh * ow), q / ow % oh, q % ow];
                for r in 0..k.iter().product() {
                    let t = [r / (k[1] * k[2]), r / k[2] % k[1], r % k[2]];
                    let i = [0, 1, 2].map(|a| (o[a] * s[a] + t[a]) as isize - p[a] as isize);
                    if i.iter()
                        .zip([d, h, wd])
                        .all(|(&i, size)| i >= 0 && i < size as isize)
                    {
                        let [iz, iy, ix] = i.map(|v| v as usize);
                        f(b, c, q, r, (((b * ci + c) * d + iz) * h + iy) * wd + ix);
                    }
                }
            }
        }
    }
    out
}

/// The bit patterns of f32 values, for comparisons that must be exact.
fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A conv's input gradient by its definition, in f64: dX[b][c][i] = Σ dy[b][o][q] · w[o][c][r] over the output
/// positions q and taps r that read input i.
fn input_gradient_by_definition(dy: &[f64], w: &[f64], g: &ConvGeom) -> Vec<f64> {
    let (np, kk) = (g.p_out(), g.k.iter().product::<usize>());
    let mut want = vec![0.0f64; g.n * g.cin * g.p_in()];
    for o in 0..g.cout {
        for_each_tap(
            [g.n, g.cin, g.ins[0], g.ins[1], g.ins[2]],
            g.k,
            g.stride,
            g.pad,
            |b, c, q, r, xi| {
                want[xi] += dy[(b * g.cout + o) * np + q] * w[(o * g.cin + c) * kk + r];
            },
        );
    }
    want
}

/// A conv's weight gradient by its definition, in f64: dW[o][c][r] = Σ dy[b][o][q] · x[b][c][the tap of q and
/// r] over the taps inside x.
fn weight_gradient_by_definition(x: &[f64], dy: &[f64], g: &ConvGeom) -> Vec<f64> {
    let (np, kk) = (g.p_out(), g.k.iter().product::<usize>());
    let mut want = vec![0.0f64; g.cout * g.kdim()];
    for o in 0..g.cout {
        for_each_tap(
            [g.n, g.cin, g.ins[0], g.ins[1], g.ins[2]],
            g.k,
            g.stride,
            g.pad,
            |b, c, q, r, xi| {
                want[(o * g.cin + c) * kk + r] += dy[(b * g.cout + o) * np + q] * x[xi];
            },
        );
    }
    want
}

/// The largest |want - got| of an f32 result against its f64 reference.
fn max_error(want: &[f64], got: &[f32]) -> f64 {
    want.iter()
        .zip(got)
        .map(|(a, &b)| (a - b as f64).abs())
        .fold(0.0, f64::max)
}

/// A conv's test data: x, w, a bias and dy in f64, uniform in ±1 from the seeds `seed`, `seed` + 100, + 200
/// and + 300, and their f32 copies.
fn conv_case_data(g: &ConvGeom, seed: u64) -> ([Tensor<f64>; 4], [Tensor<f32>; 4]) {
    let ([d, h, w], k) = (g.ins, g.k);
    let x = rt(&[g.n, g.cin, d, h, w], -1.0, 1.0, seed);
    let wt = rt(&[g.cout, g.cin, k[0], k[1], k[2]], -1.0, 1.0, seed + 100);
    let b = rt(&[g.cout], -1.0, 1.0, seed + 200);
    let dy = rt(&[g.n * g.cout * g.p_out()], -1.0, 1.0, seed + 300);
    let f32s = [&x, &wt, &b, &dy].map(|t| t.cast::<f32>());
    ([x, wt, b, dy], f32s)
}

/// Direct 3D convolution in f64 by its definition.
fn naive_conv3d(
    x: &[f64],
    xs: [usize; 5],
    w: &[f64],
    ws: [usize; 5],
    b: Option<&[f64]>,
    s: [usize; 3],
    p: [usize; 3],
) -> (Vec<f64>, [usize; 5]) {
    let [n, ci, co] = [xs[0], xs[1], ws[0]];
    let (k, kk) = ([ws[2], ws[3], ws[4]], ws[2] * ws[3] * ws[4]);
    let out = [0, 1, 2].map(|i| (xs[i + 2] + 2 * p[i] - k[i]) / s[i] + 1);
    let np = out.iter().product::<usize>();
    let mut y: Vec<f64> = (0..n * co * np)
        .map(|i| b.map_or(0.0, |b| b[i / np % co]))
        .collect();
    for o in 0..co {
        for_each_tap(xs, k, s, p, |bi, c, q, r, xi| {
            y[(bi * co + o) * np + q] += x[xi] * w[(o * ci + c) * kk + r];
        });
    }
    (y, [n, co, out[0], out[1], out[2]])
}

#[test]
fn tiled_conv_matches_direct_convolution() {
    let cases = [
        ([2, 3, 1, 9, 11], [4, 3, 1, 3, 3], [1, 2, 2], [0, 1, 1]),
        ([1, 5, 1, 8, 8], [6, 5, 1, 1, 1], [1, 1, 1], [0, 0, 0]),
        ([1, 2, 1, 13, 10], [3, 2, 1, 7, 7], [1, 2, 2], [0, 3, 3]),
        ([1, 3, 5, 6, 4], [2, 3, 3, 3, 3], [1, 1, 1], [1, 1, 1]),
        ([2, 2, 6, 5, 7], [3, 2, 3, 3, 3], [2, 2, 2], [1, 1, 1]),
        ([1, 4, 4, 4, 4], [2, 4, 1, 1, 1], [2, 2, 2], [0, 0, 0]),
        // three items side by side in one chunk, each with more positions than the gather table takes
        ([3, 2, 1, 12, 13], [3, 2, 1, 3, 3], [1, 1, 1], [0, 1, 1]),
    ];
    for (i, (xs, ws, s, p)) in cases.into_iter().enumerate() {
        let x = rt(&xs, -1.0, 1.0, i as u64);
        let w = rt(&ws, -1.0, 1.0, 100 + i as u64);
        let b = rt(&[ws[0]], -1.0, 1.0, 200 + i as u64);
        let (want, ys) = naive_conv3d(x.data(), xs, w.data(), ws, Some(b.data()), s, p);
        for budget in [None, Some(8 * ws[1] * ws[2] * ws[3] * ws[4] * 5)] {
            set_thread_im2col_budget(budget);
            let got = if xs[2] == 1 && ws[2] == 1 {
                let x2 = x.reshape(&[xs[0], xs[1], xs[3], xs[4]]);
                let w2 = w.reshape(&[ws[0], ws[1], ws[3], ws[4]]);
                x2.conv2d(&w2, Some(&b), [s[1], s[2]], [p[1], p[2]])
                    .reshape(&ys)
            } else {
                x.conv3d(&w, Some(&b), s, p)
            };
            assert_eq!(got.shape(), ys);
            let err = got.max_abs_diff(&Tensor::from_vec(want.clone(), &ys));
            assert!(err < 1e-12, "case {i} budget {budget:?}: f64 error {err}");
            // f32 within rounding
            let got32 = x
                .cast::<f32>()
                .conv3d(&w.cast::<f32>(), Some(&b.cast::<f32>()), s, p);
            let err32 = got32
                .cast::<f64>()
                .max_abs_diff(&Tensor::from_vec(want.clone(), &ys));
            assert!(err32 < 1e-4, "case {i}: f32 error {err32}");
        }
        set_thread_im2col_budget(None);
    }
}

/// f32 convolutions pack their im2col panels straight from the input (no stored im2col matrix); f64 stores
/// it. At shapes whose im2col rows the packed GEMM asks for in pieces (kdim across k blocks, positions across
/// panels, several items side by side, tiles inside one item, strides of 2 and 3 (the rows read from the input
/// split into phases), large pointwise items one at a time),
/// both agree within f32 rounding, and the input and weight gradients are the forward's adjoints.
#[test]
fn implicit_im2col_matches_stored_and_gradients_are_adjoints() {
    let cases = [
        // (n, cin, cout, ins, k, stride, pad)
        (2, 12, 13, [5, 9, 13], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (1, 7, 5, [4, 11, 37], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
        // a different stride per axis (x by 3: each input row dealt to three phases)
        (2, 5, 3, [3, 20, 23], [3, 3, 3], [1, 2, 3], [1, 1, 1]),
        (3, 40, 9, [1, 6, 7], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        // strided 1x1 convs (downsamples): the pointwise conv of the subsampled input
        (2, 6, 5, [3, 7, 9], [1, 1, 1], [2, 2, 2], [0, 0, 0]),
        (3, 5, 4, [1, 9, 8], [1, 1, 1], [1, 2, 3], [0, 0, 0]),
        // pointwise items of 528 positions: one product per item, operands read in place
        (3, 9, 7, [1, 24, 22], [1, 1, 1], [1, 1, 1], [0, 0, 0]),
    ];
    for (i, &(n, cin, cout, ins, k, s, p)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, s, p);
        let x = rt(&[n * cin * g.p_in()], -1.0, 1.0, 300 + i as u64);
        let w = rt(&[cout * g.kdim()], -1.0, 1.0, 400 + i as u64);
        let dy = rt(&[n * cout * g.p_out()], -1.0, 1.0, 500 + i as u64);
        let (x32, w32, dy32) = (x.cast::<f32>(), w.cast::<f32>(), dy.cast::<f32>());
        // the default budget, and one that cuts an item's positions into tiles of 100 columns
        for budget in [None, Some(100 * g.kdim() * 4)] {
            set_thread_im2col_budget(budget);
            let y = conv_forward(x.data(), w.data(), None, &g);
            let y32 = conv_forward(x32.data(), w32.data(), None, &g);
            let dw = conv_backward_weight(x.data(), dy.data(), &g);
            let dw32 = conv_backward_weight(x32.data(), dy32.data(), &g);
            set_thread_im2col_budget(None);
            let worst = |a: &[f64], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(a, &b)| (a - b as f64).abs())
                    .fold(0.0, f64::max)
            };
            let (ey, ew) = (worst(&y, &y32), worst(&dw, &dw32));
            assert!(
                ey < 1e-6 * g.kdim() as f64,
                "case {i} {budget:?}: forward error {ey}"
            );
            let positions = (n * g.p_out()) as f64;
            assert!(
                ew < 1e-6 * positions,
                "case {i} {budget:?}: weight-gradient error {ew}"
            );
            // and the values are not all zero
            assert!(y.iter().any(|v| v.abs() > 0.5) && dw.iter().any(|v| v.abs() > 0.5));
            // the input and weight gradients are the adjoints of the forward map (y is linear in x and in
            // w): <y, dy> = <x, dx> = <w, dw>, in f64 and in f32
            let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f64>();
            let dot32 = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum::<f64>()
            };
            set_thread_im2col_budget(budget);
            let dx = conv_backward_data(dy.data(), w.data(), &g);
            let dx32 = conv_backward_data(dy32.data(), w32.data(), &g);
            set_thread_im2col_budget(None);
            let want = dot(&y, dy.data());
            let scale = dot(&y, &y).sqrt() * dot(dy.data(), dy.data()).sqrt();
            for (what, got, tol) in [
                ("<x, dx>", dot(x.data(), &dx), 1e-12),
                ("<w, dw>", dot(w.data(), &dw), 1e-12),
                ("<x, dx> f32", dot32(x32.data(), &dx32), 1e-5),
                ("<w, dw> f32", dot32(w32.data(), &dw32), 1e-5),
            ] {
                assert!(
                    (got - want).abs() < tol * scale,
                    "case {i} {budget:?}: {what} = {got}, <y, dy> = {want}"
                );
            }
        }
    }
}

/// Direct convolutions (B read in place from the zero-padded input, split into the stride's phases) give the
/// same bits as implicit im2col, forward (with a bias) and for the input gradient of same-size convs (the
/// forward of the flipped weights), and match the definition: rows of a tile's width and of an odd number of
/// half tiles (8, 24, 40: tiles whose halves lie in two rows), rows of no whole number of half tiles (20, 7,
/// and 5, 3, 2, shorter than a half: computed a plane at a time over the padded width, or as rows padded to
/// whole vectors, whichever computes fewer columns; the extra columns dropped), an odd number of halves in all (a
/// last tile of one half), several k blocks, partial row panels, several items, a 5x5 kernel, an unpadded
/// 3x3x3, and strides of 2 (a 7x7 stem, a 3x3x3, x only); on 1 and 2 threads.
#[test]
fn direct_conv_matches_im2col_bit_for_bit() {
    let cases = [
        // (n, cin, cout, ins, k, stride, pad)
        (2, 12, 13, [5, 9, 16], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (1, 3, 7, [1, 11, 24], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (2, 5, 4, [1, 7, 8], [1, 5, 5], [1, 1, 1], [0, 2, 2]),
        (1, 4, 9, [3, 8, 26], [3, 3, 3], [1, 1, 1], [0, 0, 0]),
        (1, 10, 6, [4, 5, 40], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        // strided: a 7x7/2 stem, a 3x3x3/2, and a stride along x only (the input split into phases)
        (2, 3, 5, [1, 21, 32], [1, 7, 7], [1, 2, 2], [0, 3, 3]),
        (1, 4, 6, [6, 9, 16], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
        (1, 3, 4, [1, 5, 31], [1, 3, 3], [1, 1, 2], [0, 1, 1]),
        // rows that are no whole number of vectors on either kernel (20 and 7 columns: computed over a padded
        // grid, the extra columns dropped), stride 1 and 2
        (2, 6, 5, [1, 6, 20], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (1, 3, 4, [1, 9, 13], [1, 3, 3], [1, 2, 2], [0, 1, 1]),
        // rows shorter than a half (5, 3 and 2 columns), several items, stride 1 and 2, 2D and 3D
        (3, 5, 7, [1, 4, 5], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (4, 4, 6, [1, 3, 3], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (2, 3, 4, [1, 8, 10], [1, 3, 3], [1, 2, 2], [0, 1, 1]),
        (2, 3, 4, [3, 4, 2], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
    ];
    for (i, &(n, cin, cout, ins, k, s, p)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, s, p);
        let ([x, w, b, _], [x32, w32, b32, dy32]) = conv_case_data(&g, 600 + i as u64);
        let run = |direct, threads| {
            in_pool(threads, || {
                set_thread_broadcast_conv(Some(false));
                set_thread_direct_conv(Some(direct));
                assert_eq!(runs_direct(&g), direct && Kernel::detected().is_some());
                let y = conv_forward(x32.data(), w32.data(), Some(b32.data()), &g);
                let dx = conv_backward_data(dy32.data(), w32.data(), &g);
                set_thread_direct_conv(None);
                set_thread_broadcast_conv(None);
                (y, dx)
            })
        };
        let (y0, dx0) = run(false, 2);
        let (y1, dx1) = run(true, 2);
        let (y2, dx2) = run(true, 1);
        assert_eq!(bits(&y0), bits(&y1), "case {i}: forward bits");
        assert_eq!(bits(&dx0), bits(&dx1), "case {i}: input-gradient bits");
        assert_eq!(
            bits(&y1),
            bits(&y2),
            "case {i}: forward bits, 1 vs 2 threads"
        );
        assert_eq!(
            bits(&dx1),
            bits(&dx2),
            "case {i}: input-gradient bits, 1 vs 2 threads"
        );
        let xs = [n, cin, ins[0], ins[1], ins[2]];
        let ws = [cout, cin, k[0], k[1], k[2]];
        let (want, _) = naive_conv3d(x.data(), xs, w.data(), ws, Some(b.data()), s, p);
        let err = max_error(&want, &y1);
        assert!(
            err < 1e-5 * g.kdim() as f64,
            "case {i}: direct forward error {err}"
        );
        assert!(y1.iter().any(|v| v.abs() > 0.5) && dx1.iter().any(|v| v.abs() > 0.5));
    }
}

/// Broadcast convolutions (tiles of 12 output positions x 32 output channels, each position's input broadcast
/// from the zero-padded input split into the stride's phases) give the same bits as implicit im2col, forward
/// with a bias and a ReLU in the store and for the input gradient of same-size convs (the forward of the
/// flipped weights), and match the definition, as do the input gradient of strided convs (one broadcast product
/// per phase of the input) and the weight gradient (12 taps x 32 channels per tile, the reduction over the
/// positions of all items); on 1 and 2 threads. Output channels of 1, 7, 32, 33 and 70
/// (partial, whole, one-and-a-bit and three panels), output positions per item of 4 to 784 (tiles of 12 and a
/// shorter last one, tiles whose positions cross output rows), several k blocks (k = 1728 and 324), 2D and 3D,
/// a 7x7 and a 5x5 kernel, an unpadded 3x3x3, strides of 2 (a stem, a 3x3x3, x only, a 2x2x2 with one tap per
/// phase, odd input sizes), input channels over two panels.
#[test]
fn broadcast_conv_matches_im2col_bit_for_bit() {
    let cases = [
        // (n, cin, cout, ins, k, stride, pad)
        (2, 12, 13, [5, 9, 16], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (1, 64, 33, [4, 6, 7], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (3, 5, 70, [1, 4, 5], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (1, 3, 32, [1, 28, 28], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
        (2, 4, 1, [1, 7, 9], [1, 3, 3], [1, 2, 2], [0, 1, 1]),
        (2, 5, 7, [1, 7, 8], [1, 5, 5], [1, 1, 1], [0, 2, 2]),
        (1, 4, 9, [3, 8, 26], [3, 3, 3], [1, 1, 1], [0, 0, 0]),
        (2, 3, 5, [1, 21, 32], [1, 7, 7], [1, 2, 2], [0, 3, 3]),
        (1, 4, 40, [6, 9, 16], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
        (1, 3, 4, [1, 5, 31], [1, 3, 3], [1, 1, 2], [0, 1, 1]),
        // input channels over two panels (a transposed conv's 2x2x2/2 adjoint, whose windows do not overlap,
        // runs as the pointwise conv of its patches instead: conv_of_disjoint_windows_matches_its_definition)
        (1, 40, 8, [1, 9, 10], [1, 3, 3], [1, 2, 2], [0, 1, 1]),
        // a same-size dX whose input channels end in a partial panel
        (1, 40, 6, [3, 5, 6], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
    ];
    for (i, &(n, cin, cout, ins, k, s, p)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, s, p);
        let ([x, w, b, dy], [x32, w32, b32, dy32]) = conv_case_data(&g, 1600 + i as u64);
        let run = |broadcast, threads| {
            in_pool(threads, || {
                set_thread_broadcast_conv(Some(broadcast));
                set_thread_direct_conv(Some(false));
                assert_eq!(
                    runs_broadcast(&g),
                    broadcast && Kernel::detected() == Some(Kernel::Avx512)
                );
                let epi = RowEpilogue {
                    bias: Some(b32.data()),
                    relu: true,
                };
                let y = conv_forward(x32.data(), w32.data(), Some(b32.data()), &g);
                let yr = conv_forward_epilogue(x32.data(), w32.data(), epi, &g);
                let dx = conv_backward_data(dy32.data(), w32.data(), &g);
                let dw = conv_backward_weight(x32.data(), dy32.data(), &g);
                set_thread_direct_conv(None);
                set_thread_broadcast_conv(None);
                (y, yr, dx, dw)
            })
        };
        let (y0, yr0, dx0, _) = run(false, 2);
        let (y1, yr1, dx1, dw1) = run(true, 2);
        let (y2, yr2, dx2, dw2) = run(true, 1);
        assert_eq!(bits(&y0), bits(&y1), "case {i}: forward bits");
        assert_eq!(bits(&yr0), bits(&yr1), "case {i}: forward + ReLU bits");
        // a same-size conv's dX is a forward conv (im2col's bits); a strided one sums per phase
        if s == [1, 1, 1] && g.outs == ins {
            assert_eq!(bits(&dx0), bits(&dx1), "case {i}: input-gradient bits");
        }
        let want_dx = input_gradient_by_definition(dy.data(), w.data(), &g);
        let err = max_error(&want_dx, &dx1);
        assert!(
            err < 1e-5 * (g.cout * g.k.iter().product::<usize>()) as f64,
            "case {i}: broadcast dX error {err}"
        );
        assert_eq!(bits(&y1), bits(&y2), "case {i}: forward, 1 vs 2 threads");
        assert_eq!(bits(&yr1), bits(&yr2), "case {i}: ReLU, 1 vs 2 threads");
        assert_eq!(bits(&dx1), bits(&dx2), "case {i}: dX, 1 vs 2 threads");
        assert_eq!(bits(&dw1), bits(&dw2), "case {i}: dW, 1 vs 2 threads");
        let want_dw = weight_gradient_by_definition(x.data(), dy.data(), &g);
        let reduction = (n * g.p_out()) as f64;
        let err = max_error(&want_dw, &dw1);
        assert!(
            err < 1e-6 * reduction,
            "case {i}: broadcast dW error {err} over {reduction} terms"
        );
        assert!(dw1.iter().any(|v| v.abs() > 1.0));
        let xs = [n, cin, ins[0], ins[1], ins[2]];
        let ws = [cout, cin, k[0], k[1], k[2]];
        let (want, _) = naive_conv3d(x.data(), xs, w.data(), ws, Some(b.data()), s, p);
        let err = max_error(&want, &y1);
        assert!(
            err < 1e-5 * g.kdim() as f64,
            "case {i}: broadcast forward error {err}"
        );
        assert!(yr1.iter().zip(&y1).all(|(&r, &y)| r == y.max(0.0)));
        assert!(yr1.contains(&0.0) && yr1.iter().any(|&v| v > 0.5));
        assert!(dx1.iter().any(|v| v.abs() > 0.5));
    }
}

/// A conv whose windows do not overlap (no padding, each kernel extent at most its stride: the neck's 2x2x2 /
/// stride-2 conv behind its transposed conv, the strided 1x1 downsamples, a 1x3 / (2, 3) 2D one, inputs that
/// leave a tail outside every window) runs as the pointwise conv of its patches: forward, dX and dW against
/// their f64 definitions, in f32 and f64, and bit for bit on 1 and 2 threads.
#[test]
fn conv_of_disjoint_windows_matches_its_definition() {
    let cases = [
        // (n, cin, cout, ins, k, stride)
        (2, 6, 5, [4, 6, 8], [2, 2, 2], [2, 2, 2]),
        (1, 40, 33, [5, 7, 9], [2, 2, 2], [2, 2, 2]),
        (2, 7, 9, [3, 8, 11], [1, 1, 1], [2, 2, 2]),
        (1, 5, 4, [1, 9, 14], [1, 1, 3], [1, 2, 3]),
    ];
    for (i, &(n, cin, cout, ins, k, s)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, s, [0; 3]);
        let ([x, w, b, dy], [x32, w32, b32, dy32]) = conv_case_data(&g, 1700 + i as u64);
        let xs = [n, cin, ins[0], ins[1], ins[2]];
        let ws = [cout, cin, k[0], k[1], k[2]];
        let (y, _) = naive_conv3d(x.data(), xs, w.data(), ws, Some(b.data()), s, [0; 3]);
        let dx = input_gradient_by_definition(dy.data(), w.data(), &g);
        let dw = weight_gradient_by_definition(x.data(), dy.data(), &g);
        let run = |threads| {
            in_pool(threads, || {
                (
                    conv_forward(x32.data(), w32.data(), Some(b32.data()), &g),
                    conv_backward_data(dy32.data(), w32.data(), &g),
                    conv_backward_weight(x32.data(), dy32.data(), &g),
                )
            })
        };
        let ((y2, dx2, dw2), (y1, dx1, dw1)) = (run(2), run(1));
        for (what, want, two, one, terms) in [
            ("forward", &y, &y2, &y1, g.kdim()),
            ("dX", &dx, &dx2, &dx1, cout),
            ("dW", &dw, &dw2, &dw1, n * g.p_out()),
        ] {
            assert_eq!(bits(one), bits(two), "case {i} {what}: 1 vs 2 threads");
            let err = max_error(want, two);
            assert!(
                err < 1e-6 * terms as f64,
                "case {i} {what}: error {err} over {terms} terms"
            );
        }
        // the tail outside every window gets no gradient, and f64 matches the definition to rounding
        assert!(dx.iter().zip(&dx2).all(|(a, &b)| (*a == 0.0) == (b == 0.0)));
        let dx64 = conv_backward_data(dy.data(), w.data(), &g);
        let y64 = conv_forward(x.data(), w.data(), Some(b.data()), &g);
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-12);
        assert!(close(&dx64, &dx) && close(&y64, &y), "case {i}: f64");
    }
}

/// The weight gradient on the im2col path (the broadcast path forbidden: colᵀ's rows made per tile and packed
/// by register transposes) against its definition in f64, and bit for bit on 1 and 2 threads: output rows of
/// 16 and of 20, several k blocks per item, partial column panels, two items, strides of 2, a 2D conv.
#[test]
fn im2col_weight_gradient_matches_its_definition() {
    let cases = [
        // (n, cin, cout, ins, k, stride, pad)
        (2, 5, 7, [4, 6, 16], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (1, 3, 4, [6, 8, 32], [3, 3, 3], [2, 2, 2], [1, 1, 1]),
        (1, 4, 6, [3, 5, 20], [3, 3, 3], [1, 1, 1], [1, 1, 1]),
        (2, 6, 5, [1, 9, 16], [1, 3, 3], [1, 1, 1], [0, 1, 1]),
    ];
    for (i, &(n, cin, cout, ins, k, s, p)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, s, p);
        let x = rt(
            &[n, cin, ins[0], ins[1], ins[2]],
            -1.0,
            1.0,
            1200 + i as u64,
        );
        let dy = rt(&[n * cout * g.p_out()], -1.0, 1.0, 1300 + i as u64);
        let (x32, dy32) = (x.cast::<f32>(), dy.cast::<f32>());
        let run = |threads| {
            in_pool(threads, || {
                set_thread_broadcast_conv(Some(false));
                let dw = conv_backward_weight(x32.data(), dy32.data(), &g);
                set_thread_broadcast_conv(None);
                dw
            })
        };
        let (dw2, dw1) = (run(2), run(1));
        assert_eq!(bits(&dw1), bits(&dw2), "case {i}: 1 vs 2 threads");
        let want = weight_gradient_by_definition(x.data(), dy.data(), &g);
        let reduction = (n * g.p_out()) as f64;
        let err = max_error(&want, &dw2);
        assert!(
            err < 1e-6 * reduction,
            "case {i}: error {err} over {reduction} terms"
        );
        assert!(
            dw2.iter().any(|v| v.abs() > 1.0),
            "case {i}: a gradient that is all small"
        );
    }
}

/// A same-size conv's input gradient on the packed kernel packs its adjoint's weights (channels swapped, kernel
/// offsets reversed) straight from the conv's weights; the bits are those of the forward conv of the stored
/// flipped, transposed weights: input channels that fill no whole row panel, several k blocks, a weight matrix
/// large enough to be packed in parallel, a 3x3x3 kernel; on 1 and 2 threads.
#[test]
fn same_size_input_gradient_packs_the_adjoint_weights_in_place() {
    let cases = [
        // (n, cin, cout, ins, k, pad)
        (2, 13, 40, [1, 6, 7], [1, 3, 3], [0, 1, 1]),
        (1, 70, 420, [1, 4, 5], [1, 3, 3], [0, 1, 1]),
        (1, 7, 11, [3, 4, 5], [3, 3, 3], [1, 1, 1]),
    ];
    for (i, &(n, cin, cout, ins, k, p)) in cases.iter().enumerate() {
        let g = ConvGeom::new(n, cin, cout, ins, k, [1, 1, 1], p);
        let kk = k.iter().product::<usize>();
        let w = rt(&[cout * cin * kk], -1.0, 1.0, 1000 + i as u64).cast::<f32>();
        let dy = rt(&[n * cout * g.p_out()], -1.0, 1.0, 1100 + i as u64).cast::<f32>();
        // v[c][o][kk - 1 - r] = w[o][c][r], stored
        let mut v = vec![0.0f32; w.data().len()];
        for o in 0..cout {
            for c in 0..cin {
                for r in 0..kk {
                    v[(c * cout + o) * kk + kk - 1 - r] = w.data()[(o * cin + c) * kk + r];
                }
            }
        }
        let adjoint = ConvGeom::new(n, cout, cin, ins, k, [1, 1, 1], p);
        let want = conv_forward(dy.data(), &v, None, &adjoint);
        for threads in [1, 2] {
            let dx = in_pool(threads, || conv_backward_data(dy.data(), w.data(), &g));
            assert_eq!(bits(&dx), bits(&want), "case {i}, {threads} threads");
        }
        assert!(want.iter().any(|x| x.abs() > 0.5), "case {i}: not all zero");
    }
}

#[test]
fn conv_transpose3d_matches_its_definition() {
    // out[co, i*s - p + k] += x[ci, i] * w[ci, co, k]
    let (ci, co, d, k, s, p) = (3, 2, 3, 2, 2, 0);
    let x = rt(&[1, ci, d, d, d], -1.0, 1.0, 5);
    let w = rt(&[ci, co, k, k, k], -1.0, 1.0, 6);
    let o = (d - 1) * s + k - 2 * p;
    let mut want = vec![0.0; co * o * o * o];
    for c in 0..ci {
        for q in 0..co {
            for z in 0..d {
                for y in 0..d {
                    for xx in 0..d {
                        for a in 0..k {
                            for b in 0..k {
                                for e in 0..k {
                                    let (oz, oy, ox) =
                                        (z * s + a - p, y * s + b - p, xx * s + e - p);
                                    want[((q * o + oz) * o + oy) * o + ox] +=
                                        x.at(&[0, c, z, y, xx]) * w.at(&[c, q, a, b, e]);
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    let got = x.conv_transpose3d(&w, None, [s; 3], [p; 3], [0; 3]);
    assert_eq!(got.shape(), [1, co, o, o, o]);
    assert!(got.max_abs_diff(&Tensor::from_vec(want, &[1, co, o, o, o])) < 1e-12);
}

#[test]
fn faer_matches_matrixmultiply_on_awkward_shapes() {
    for (i, &(m, n, k)) in [
        (1, 1, 1),
        (7, 13, 5),
        (33, 1, 17),
        (1, 65, 9),
        (129, 31, 257),
        (250, 70, 3),
    ]
    .iter()
    .enumerate()
    {
        let a = rt(&[m, k], -1.0, 1.0, i as u64);
        let b = rt(&[k, n], -1.0, 1.0, 50 + i as u64);
        let want = gemm_matrixmultiply(m, n, k, a.data(), b.data());
        let got = a.matmul(&b);
        assert!(got.max_abs_diff(&Tensor::from_vec(want, &[m, n])) < 1e-12 * k as f64);
        let (a32, b32) = (a.cast::<f32>(), b.cast::<f32>());
        let want32 = gemm_matrixmultiply(m, n, k, a32.data(), b32.data());
        let got32 = a32.matmul(&b32);
        assert!(got32.max_abs_diff(&Tensor::from_vec(want32, &[m, n])) < 1e-5 * k as f64);
        // transposed operands through the same kernel
        let at = a.transpose(0, 1);
        let mut c = vec![0.0; m * n];
        gemm(
            m,
            n,
            k,
            at.data(),
            true,
            b.data(),
            false,
            &mut c,
            false,
            1.0,
            faer::Par::Seq,
        );
        assert!(Tensor::from_vec(c, &[m, n]).max_abs_diff(&got) < 1e-12 * k as f64);
    }
}

#[test]
fn strided_gemm_writes_only_its_block() {
    // a 3x4 block inside a 3x10 row-major matrix filled with a canary
    let (m, n, k, ld) = (3, 4, 5, 10);
    let a = rt(&[m, k], -1.0, 1.0, 1);
    let b = rt(&[k, n], -1.0, 1.0, 2);
    let mut c = vec![99.0; m * ld];
    gemm_into_strided(
        m,
        n,
        k,
        a.data(),
        false,
        b.data(),
        false,
        &mut c[2..],
        ld,
        false,
        faer::Par::rayon(2),
    );
    let want = a.matmul(&b);
    for r in 0..m {
        for col in 0..ld {
            let v = c[r * ld + col];
            if (2..2 + n).contains(&col) {
                assert!((v - want.at(&[r, col - 2])).abs() < 1e-12);
            } else {
                assert_eq!(v, 99.0, "write outside the block at ({r}, {col})");
            }
        }
    }
}

#[test]
fn bilinear_and_grid_sample_semantics() {
    // 1x1x2x3 map [[0, 1, 2], [3, 4, 5]]
    let m = Tensor::<f64>::from_f64s(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0], &[1, 1, 2, 3]);
    let pts = Tensor::<f64>::from_f64s(
        &[0.0, 0.0, 2.0, 1.0, 0.5, 0.5, -0.5, 0.0, 2.5, 1.0, 1.0, -1.0],
        &[1, 6, 2],
    );
    let v = m.bilinear_sample(&pts).to_vec();
    // exact pixels, centre of a cell, half outside (zero padding), fully outside
    assert_eq!(v, vec![0.0, 5.0, 2.0, 0.0, 2.5, 0.0]);
    // grid_sample align_corners=True: (-1,-1) -> pixel (0,0), (1,1) -> (W-1, H-1)
    let g = Tensor::<f64>::from_f64s(&[-1.0, -1.0, 1.0, 1.0, 0.0, 0.0], &[1, 1, 3, 2]);
    assert_eq!(m.grid_sample(&g, true).to_vec(), vec![0.0, 5.0, 2.5]);
    // align_corners=False: (-1,-1) -> pixel (-0.5,-0.5): one quarter of pixel (0,0); (0,0) -> (1, 0.5)
    let v = m.grid_sample(&g, false).to_vec();
    assert!(
        (v[0] - 0.0).abs() < 1e-12
            && (v[1] - 0.25 * 5.0).abs() < 1e-12
            && (v[2] - 2.5).abs() < 1e-12
    );
    // trilinear: centre of a 2x2x2 cube is the mean of its corners
    let cube = rt(&[1, 1, 2, 2, 2], 0.0, 1.0, 3);
    let mean = cube.data().iter().sum::<f64>() / 8.0;
    let c = cube
        .trilinear_sample(&Tensor::from_f64s(&[0.5, 0.5, 0.5], &[1, 1, 3]))
        .item();
    assert!((c - mean).abs() < 1e-12);
    let corner = cube
        .trilinear_sample(&Tensor::from_f64s(&[1.0, 0.0, 1.0], &[1, 1, 3]))
        .item();
    assert_eq!(corner, cube.at(&[0, 0, 1, 0, 1]));
}

#[test]
fn trilinear_resize_gives_the_reference_valid_mask_rule() {
    // integer view counts on a 40x40x16 grid; level 1 = mean of indices {2i, 2i+1}, level 2 = mean of
    // {4i+1, 4i+2} (docs/reference.md, "Head: valid mask"), and round(mean) >= 1 iff the 8 counts sum to >= 5
    let mut r = go_n3rdet::SeededRng::new(4);
    let counts: Vec<f64> = (0..40 * 40 * 16)
        .map(|_| r.below(3) as f64 * (r.below(2) as f64))
        .collect();
    let t = Tensor::<f64>::from_vec(counts.clone(), &[1, 1, 40, 40, 16]);
    for (size, off, step) in [([20, 20, 8], 0usize, 2usize), ([10, 10, 4], 1, 4)] {
        let got = t.resize_trilinear(size);
        for z in 0..size[0] {
            for y in 0..size[1] {
                for x in 0..size[2] {
                    let mut s = 0.0;
                    for a in 0..2 {
                        for b in 0..2 {
                            for c in 0..2 {
                                s += counts[((z * step + off + a) * 40 + y * step + off + b) * 16
                                    + x * step
                                    + off
                                    + c];
                            }
                        }
                    }
                    let v = got.at(&[0, 0, z, y, x]);
                    assert!((v - s / 8.0).abs() < 1e-12);
                    assert_eq!((v.round_ties_even() >= 1.0), s >= 5.0);
                }
            }
        }
    }
}

#[test]
fn max_pool_and_nearest_upsample_match_brute_force() {
    // values only (no gradient tracked: the separable path), over full and partial windows at the edges
    let x = rt(&[2, 3, 7, 9], -1.0, 1.0, 8);
    for (k, s, p) in [(3, 2, 1), (2, 2, 0), (3, 1, 1), (3, 3, 1)] {
        let y = x.max_pool2d(k, s, p);
        let (ho, wo) = ((7 + 2 * p - k) / s + 1, (9 + 2 * p - k) / s + 1);
        assert_eq!(y.shape(), [2, 3, ho, wo]);
        for n in 0..2 {
            for c in 0..3 {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut best = f64::NEG_INFINITY;
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = (
                                    (oy * s + ky) as isize - p as isize,
                                    (ox * s + kx) as isize - p as isize,
                                );
                                if iy >= 0 && ix >= 0 && iy < 7 && ix < 9 {
                                    best = best.max(x.at(&[n, c, iy as usize, ix as usize]));
                                }
                            }
                        }
                        assert_eq!(y.at(&[n, c, oy, ox]), best, "k {k} s {s} p {p}");
                    }
                }
            }
        }
    }
    // ties: the gradient goes to the first maximum in window scan order (values on a coarse grid tie often),
    // for the stem's 3x3/2/1 and a 2x2/2 window over sizes that leave a partial window at the edges
    for (k, s, p, h, w) in [(3, 2, 1, 7, 9), (2, 2, 0, 6, 5), (3, 1, 1, 4, 6)] {
        let q = Tensor::<f64>::from_f64s(
            &rt(&[1, 2, h, w], -1.0, 1.0, 9)
                .to_vec()
                .iter()
                .map(|v| (v * 2.0).round())
                .collect::<Vec<_>>(),
            &[1, 2, h, w],
        )
        .with_grad();
        let qv = q.to_vec();
        let y = q.max_pool2d(k, s, p);
        y.sum_all().backward();
        let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let mut want = vec![0.0; 2 * h * w];
        for c in 0..2 {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut first: Option<(usize, f64)> = None;
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) = (
                                (oy * s + ky) as isize - p as isize,
                                (ox * s + kx) as isize - p as isize,
                            );
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let i = (c * h + iy as usize) * w + ix as usize;
                            let v = qv[i];
                            if first.is_none_or(|(_, b)| v > b) {
                                first = Some((i, v));
                            }
                        }
                    }
                    let (i, v) = first.unwrap();
                    assert_eq!(y.at(&[0, c, oy, ox]), v, "k {k} s {s}: value");
                    want[i] += 1.0;
                }
            }
        }
        assert_eq!(
            q.grad().unwrap().to_vec(),
            want,
            "k {k} s {s}: gradient routing"
        );
    }
    // NaN: a window holding one gives NaN and its gradient goes to the first NaN in scan order; a window
    // without one is unaffected (with and without gradient tracking, which take different paths)
    let nan = f64::NAN;
    let vals = [0.5, nan, 2.0, nan, 1.0, -3.0, 0.0, 7.0];
    for tracked in [false, true] {
        let mut q = Tensor::<f64>::from_f64s(&vals, &[1, 2, 2, 2]);
        if tracked {
            q = q.with_grad();
        }
        let y = q.max_pool2d(2, 2, 0);
        assert!(y.at(&[0, 0, 0, 0]).is_nan(), "tracked {tracked}");
        assert_eq!(y.at(&[0, 1, 0, 0]), 7.0, "tracked {tracked}");
        if tracked {
            y.sum_all().backward();
            assert_eq!(
                q.grad().unwrap().to_vec(),
                [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
            );
        }
    }
    let u = x.upsample_nearest2d(15, 4);
    for oy in 0..15 {
        for ox in 0..4 {
            assert_eq!(
                u.at(&[1, 2, oy, ox]),
                x.at(&[1, 2, oy * 7 / 15, ox * 9 / 4])
            );
        }
    }
}

#[test]
fn batch_norm_train_and_eval_match_their_formulas() {
    let x = rt(&[3, 2, 4, 5], -2.0, 3.0, 9);
    let g = Tensor::<f64>::from_f64s(&[1.0, 2.0], &[2]);
    let b = Tensor::<f64>::from_f64s(&[0.0, -1.0], &[2]);
    let (y, st) = x.batch_norm_train(&g, &b, 1e-5);
    for c in 0..2 {
        let vals: Vec<f64> = (0..3)
            .flat_map(|n| (0..20).map(move |i| (n, i)))
            .map(|(n, i)| x.data()[(n * 2 + c) * 20 + i])
            .collect();
        let mean = vals.iter().sum::<f64>() / 60.0;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 60.0;
        assert!((st.mean[c] - mean).abs() < 1e-12 && (st.var[c] - var).abs() < 1e-12);
        let ys: Vec<f64> = (0..3)
            .flat_map(|n| (0..20).map(move |i| (n, i)))
            .map(|(n, i)| y.data()[(n * 2 + c) * 20 + i])
            .collect();
        let ym = ys.iter().sum::<f64>() / 60.0;
        let yv = ys.iter().map(|v| (v - ym).powi(2)).sum::<f64>() / 60.0;
        assert!((ym - b.data()[c]).abs() < 1e-9);
        assert!((yv.sqrt() - g.data()[c] * (var / (var + 1e-5)).sqrt()).abs() < 1e-9);
        // running stats: momentum 0.1, unbiased variance
        let (mut rm, mut rv) = (vec![0.0; 2], vec![1.0; 2]);
        st.update_running(&mut rm, &mut rv, 0.1);
        assert!((rm[c] - 0.1 * mean).abs() < 1e-12);
        assert!((rv[c] - (0.9 + 0.1 * var * 60.0 / 59.0)).abs() < 1e-12);
    }
    let e = x.batch_norm_eval(&g, &b, &[0.5, -0.5], &[4.0, 0.25], 0.0);
    assert!((e.at(&[1, 1, 2, 3]) - ((x.at(&[1, 1, 2, 3]) + 0.5) / 0.5 * 2.0 - 1.0)).abs() < 1e-12);
}

/// Training-mode BN (its statistics, output and three gradients) and the elementwise ops give the same bits on
/// every instruction set this CPU runs as on the baseline one (docs/architecture.md "Wide elementwise
/// loops"): the wider loops round every operation as the baseline's do. Planes of 231 (not a multiple of the
/// 8 lanes) and tensors of more than one parallel chunk.
#[test]
fn wide_loops_give_the_baseline_bits() {
    use go_n3rdet::kernels::simd::{Isa, set_thread_isa};
    let run = |isa: Isa| {
        set_thread_isa(Some(isa));
        let mut rng = go_n3rdet::SeededRng::new(5);
        let x = Tensor::<f32>::rand_uniform(&[2, 5, 3, 7, 11], 2.0, 9.0, &mut rng).with_grad();
        let gamma = Tensor::<f32>::rand_uniform(&[5], 0.5, 1.5, &mut rng).with_grad();
        let beta = Tensor::<f32>::rand_uniform(&[5], -0.5, 0.5, &mut rng).with_grad();
        let (y, st) = x.batch_norm_train(&gamma, &beta, 1e-5);
        let (yr, _) = x.batch_norm_train_relu(&gamma, &beta.mul_scalar(0.5), 1e-5);
        let y = y.add(&yr);
        let big = Tensor::<f32>::rand_uniform(&[3, 17, 1001], -2.0, 2.0, &mut rng).with_grad();
        let other = Tensor::<f32>::rand_uniform(&[3, 17, 1001], -2.0, 2.0, &mut rng).with_grad();
        let e = big
            .relu()
            .add_relu(&other)
            .mul(&big.sigmoid())
            .add(&other.exp());
        let loss = y.mul(&y).mean_all().add(&e.mul(&other).mean_all());
        loss.backward();
        let mut all: Vec<u64> = Vec::new();
        all.extend(st.mean.iter().chain(&st.var).map(|v| v.to_bits()));
        for t in [&y, &e] {
            all.extend(t.data().iter().map(|v| v.to_bits() as u64));
        }
        for t in [&x, &gamma, &beta, &big, &other] {
            all.extend(t.grad().unwrap().data().iter().map(|v| v.to_bits() as u64));
        }
        set_thread_isa(None);
        all
    };
    let baseline = run(Isa::Baseline);
    assert!(baseline.len() > 2 * 3 * 17 * 1001);
    let wider: Vec<Isa> = [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .filter(|i| i.is_supported())
        .collect();
    for isa in wider {
        let got = run(isa);
        let first = got.iter().zip(&baseline).position(|(a, b)| a != b);
        assert_eq!(
            first, None,
            "{isa:?} differs from the baseline at value {first:?}"
        );
    }
}

/// `batch_norm_train_relu` is BN then ReLU in one op: the same output values and the same gradients to x, γ and
/// β as the two ops, in f32 and f64, with planes of 231 (8-lane chunks and a tail) and about half the outputs
/// clamped. (Equal as numbers: where the ReLU clamps, the two ops pass on g·0, which may be −0.)
#[test]
fn batch_norm_relu_is_batch_norm_then_relu() {
    fn case<T: go_n3rdet::tensor::Float>() {
        let mut rng = go_n3rdet::SeededRng::new(11);
        let run = |fused: bool, rng: &mut go_n3rdet::SeededRng| {
            let x = Tensor::<T>::rand_uniform(&[2, 5, 3, 7, 11], -3.0, 4.0, rng).with_grad();
            let gamma = Tensor::<T>::rand_uniform(&[5], 0.5, 1.5, rng).with_grad();
            let beta = Tensor::<T>::rand_uniform(&[5], -0.5, 0.5, rng).with_grad();
            let w = Tensor::<T>::rand_uniform(&[2, 5, 3, 7, 11], -1.0, 1.0, rng);
            let y = if fused {
                x.batch_norm_train_relu(&gamma, &beta, 1e-5).0
            } else {
                x.batch_norm_train(&gamma, &beta, 1e-5).0.relu()
            };
            y.mul(&w).sum_all().backward();
            let f = |t: &Tensor<T>| t.data().iter().map(|v| v.as_f64()).collect::<Vec<f64>>();
            let grads = [&x, &gamma, &beta].map(|t| f(&t.grad().unwrap()));
            (f(&y), grads)
        };
        let (y0, g0) = run(false, &mut rng.clone());
        let (y1, g1) = run(true, &mut rng);
        let clamped = y0.iter().filter(|v| **v == 0.0).count();
        assert!(
            clamped > y0.len() / 4 && clamped < y0.len() * 3 / 4,
            "{clamped} of {}",
            y0.len()
        );
        assert_eq!(y0, y1, "outputs");
        for (k, (a, b)) in g0.iter().zip(&g1).enumerate() {
            assert_eq!(a, b, "gradient {k}");
        }
    }
    case::<f32>();
    case::<f64>();
}

/// An eval-mode BN folded into the conv before it (`Conv::forward_bn`: weights scaled per channel, the shift
/// and the ReLU in the conv's store) gives the values and gradients of conv, BN and ReLU as three ops, for 2D
/// and 3D convs with and without a bias; a training-mode BN is not folded (the same bits as the three ops).
#[test]
fn eval_batch_norm_folded_into_the_conv_matches_the_three_ops() {
    use go_n3rdet::SeededRng;
    use go_n3rdet::nn::layers::{BatchNorm, Conv, ConvSpec, Init};
    use go_n3rdet::nn::{Ctx, ParamStore};
    for (rank, bias) in [(2, false), (2, true), (3, true)] {
        let mut store = ParamStore::<f64>::new();
        let mut rng = SeededRng::new(rank as u64);
        let spec = ConvSpec {
            rank,
            cin: 3,
            cout: 4,
            k: 3,
            pad: 1,
            bias,
            init: Init::Default,
            ..ConvSpec::default()
        };
        let conv = Conv::new(&mut store, &mut rng, "c", spec);
        // a trainable affine, so that the fold's gradients to γ and β are checked too
        let bn = BatchNorm::new(&mut store, "bn", 4, true, false);
        for (name, seed) in [("bn.weight", 1), ("bn.bias", 2), ("bn.running_mean", 3)] {
            store.set(name, rt(&[4], -1.0, 1.0, seed)).unwrap();
        }
        store.set("bn.running_var", rt(&[4], 0.2, 2.0, 4)).unwrap();
        let mut xs = vec![2, 3, 5, 6];
        if rank == 3 {
            xs.push(4);
        }
        let x = rt(&xs, -1.0, 1.0, 5).with_grad();
        let params = ["c.weight", "bn.weight", "bn.bias"];
        let run = |training: bool, fused: bool| {
            store.zero_grad();
            x.zero_grad();
            let ctx = Ctx::new(&store, training);
            let y = if fused {
                conv.forward_bn(&ctx, &x, &bn, true)
            } else {
                bn.forward(&ctx, &conv.forward(&ctx, &x)).relu()
            };
            // a loss that weighs every output differently
            let wts = rt(y.shape(), -1.0, 1.0, 6);
            y.mul(&wts).sum_all().backward();
            let mut grads = vec![x.grad().unwrap().to_vec()];
            grads.extend(params.iter().map(|p| store.get(p).grad().unwrap().to_vec()));
            (y.to_vec(), grads)
        };
        let worst = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        let (y_fold, g_fold) = run(false, true);
        let (y_ops, g_ops) = run(false, false);
        assert!(y_ops.iter().any(|&v| v > 0.1) && y_ops.contains(&0.0));
        let e = worst(&y_fold, &y_ops);
        assert!(
            e < 1e-12,
            "rank {rank} bias {bias}: eval forward differs by {e}"
        );
        for (i, (a, b)) in g_fold.iter().zip(&g_ops).enumerate() {
            let e = worst(a, b);
            assert!(
                e < 1e-10,
                "rank {rank} bias {bias}: gradient {i} differs by {e}"
            );
        }
        // training mode: batch statistics, not folded
        assert_eq!(
            run(true, true),
            run(true, false),
            "rank {rank}: training mode"
        );
    }
}

#[test]
fn multi_view_mean_var_matches_brute_force() {
    use go_n3rdet::ops::fusion::bilinear_mean_var;
    let (v, h, w, c, p) = (3, 4, 5, 2, 6);
    let mut r = go_n3rdet::SeededRng::new(3);
    let maps = Tensor::<f64>::rand_uniform(&[v, h, w, c], -1.0, 1.0, &mut r);
    let pts: Vec<f64> = (0..v * p * 2)
        .map(|i| r.uniform_range(0.0, if i % 2 == 0 { 4.0 } else { 3.0 }))
        .collect();
    let valid: Vec<bool> = (0..v * p).map(|i| i % 4 != 1).collect();
    let pts_t = Tensor::from_vec(pts.clone(), &[v, p, 2]);
    let (out, count) = bilinear_mean_var(&maps, &pts_t, &valid);
    // brute force: sample each view with the plain bilinear op on (C, H, W) maps
    let chw = maps.permute(&[0, 3, 1, 2]); // (V, C, H, W)
    let sampled = chw.bilinear_sample(&pts_t); // (V, C, P)
    for j in 0..p {
        let views: Vec<usize> = (0..v).filter(|&i| valid[i * p + j]).collect();
        assert_eq!(count[j] as usize, views.len());
        for ch in 0..c {
            let f: Vec<f64> = views.iter().map(|&i| sampled.at(&[i, ch, j])).collect();
            let d = f.len() as f64 + 1e-8;
            let mean = f.iter().sum::<f64>() / d;
            let var = f.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / d;
            assert!((out.at(&[j, ch]) - mean).abs() < 1e-12);
            assert!((out.at(&[j, c + ch]) - var).abs() < 1e-12);
        }
    }
}

#[test]
fn pair_sampling_matches_sampling_every_view() {
    use go_n3rdet::ops::fusion::bilinear_pairs;
    let (v, h, w, c, n) = (3, 4, 5, 3, 7);
    let mut r = go_n3rdet::SeededRng::new(5);
    let maps = Tensor::<f64>::rand_uniform(&[v, h, w, c], -1.0, 1.0, &mut r);
    let pts: Vec<f64> = (0..v * n * 2)
        .map(|i| r.uniform_range(-1.5, if i % 2 == 0 { 5.5 } else { 4.5 }))
        .collect();
    let pts = Tensor::from_vec(pts, &[v, n, 2]);
    let pairs: Vec<(u32, u32)> = (0..n as u32)
        .flat_map(|j| [(j % 3, j), ((j + 2) % 3, j)])
        .collect();
    let out = bilinear_pairs(&maps, &pts, &pairs);
    assert_eq!(out.shape(), &[pairs.len(), c]);
    // reference: the plain bilinear op on (C, H, W) maps at every (view, point), then the pairs picked out
    let all = maps.permute(&[0, 3, 1, 2]).bilinear_sample(&pts); // (V, C, N)
    for (p, &(i, j)) in pairs.iter().enumerate() {
        for ch in 0..c {
            let want = all.at(&[i as usize, ch, j as usize]);
            assert!(
                (out.at(&[p, ch]) - want).abs() < 1e-12,
                "pair {p} channel {ch}"
            );
        }
    }
    // the map gradient of the sum equals the plain op's, restricted to the pairs
    let maps_g = maps.with_grad();
    bilinear_pairs(&maps_g, &pts, &pairs).sum_all().backward();
    let sel: Vec<f64> = (0..v * n)
        .map(|q| {
            pairs
                .iter()
                .filter(|&&(i, j)| (i as usize) * n + j as usize == q)
                .count() as f64
        })
        .collect();
    let maps_r = maps.with_grad();
    let mask = Tensor::from_vec(sel, &[v, 1, n]);
    maps_r
        .permute(&[0, 3, 1, 2])
        .bilinear_sample(&pts)
        .mul(&mask)
        .sum_all()
        .backward();
    let (a, b) = (maps_g.grad().unwrap(), maps_r.grad().unwrap());
    for (x, y) in a.data().iter().zip(b.data()) {
        assert!((x - y).abs() < 1e-12);
    }
}

#[test]
fn long_reduction_gemm_matches_f64_reference_for_every_transpose() {
    // k long enough for the split-k path (8 ranges of 1025, the last one shorter), small odd m and n
    let (m, n, k) = (7, 17, 8193);
    let a = rt(&[m * k], -1.0, 1.0, 1);
    let b = rt(&[k * n], -1.0, 1.0, 2);
    let c0 = rt(&[m * n], -1.0, 1.0, 3);
    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
        // element (i, p) of op(A) and (p, j) of op(B) in their stored layouts
        let at = |i: usize, p: usize| a.data()[if ta { p * m + i } else { i * k + p }];
        let bt = |p: usize, j: usize| b.data()[if tb { j * k + p } else { p * n + j }];
        for acc in [false, true] {
            let mut c = c0.cast::<f32>().data().to_vec();
            gemm(
                m,
                n,
                k,
                a.cast::<f32>().data(),
                ta,
                b.cast::<f32>().data(),
                tb,
                &mut c,
                acc,
                0.5,
                faer::Par::Seq,
            );
            for i in 0..m {
                for j in 0..n {
                    let dot: f64 = (0..k).map(|p| at(i, p) * bt(p, j)).sum();
                    let want = 0.5 * dot + if acc { c0.data()[i * n + j] } else { 0.0 };
                    // f32 accumulation error grows like sqrt(k)·eps·|terms|
                    let tol = 1e-6 * (k as f64).sqrt() * 4.0;
                    let got = c[i * n + j] as f64;
                    assert!(
                        (got - want).abs() < tol,
                        "ta {ta} tb {tb} acc {acc} ({i}, {j}): {got} vs {want}"
                    );
                }
            }
        }
    }
}

/// All permutations of 0..n.
fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![Vec::new()];
    }
    let mut out = Vec::new();
    for p in permutations(n - 1) {
        for i in 0..=p.len() {
            let mut q = p.clone();
            q.insert(i, n - 1);
            out.push(q);
        }
    }
    out
}

#[test]
fn permute_matches_its_index_definition() {
    // out[i0, .., ir] = x[j] with j_perm[a] = i_a; the rotations of trailing axes run as blocked batched
    // transposes, so the shapes cross the 32-wide blocks and end inside one
    for shape in [
        vec![65, 40],
        vec![3, 33, 70],
        vec![2, 35, 3, 37],
        vec![0, 4, 5],
    ] {
        let n: usize = shape.iter().product();
        let x = Tensor::<f32>::from_vec((0..n).map(|v| v as f32).collect(), &shape);
        for perm in permutations(shape.len()) {
            let y = x.permute(&perm);
            let oshape: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
            assert_eq!(y.shape(), &oshape[..], "{shape:?} {perm:?}");
            let mut idx = vec![0usize; shape.len()];
            for (k, &v) in y.data().iter().enumerate() {
                // output index of element k, then the input's flat index
                let mut r = k;
                for a in (0..oshape.len()).rev() {
                    idx[perm[a]] = r % oshape[a];
                    r /= oshape[a];
                }
                let flat = idx.iter().zip(&shape).fold(0, |f, (&i, &d)| f * d + i);
                assert_eq!(v, flat as f32, "{shape:?} {perm:?} element {k}");
            }
            // the backward is the inverse permutation
            let back = y.permute(&{
                let mut inv = vec![0; perm.len()];
                perm.iter().enumerate().for_each(|(i, &p)| inv[p] = i);
                inv
            });
            assert_eq!(back.data(), x.data());
        }
    }
}
