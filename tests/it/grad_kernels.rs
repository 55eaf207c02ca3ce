//! Finite-difference gradient properties (f64) of the kernels: convolutions, transposed convolution, pooling,
//! resizing, batch norm and bilinear / trilinear sampling.

use crate::common::*;
use go_n3rdet::Tensor;
use go_n3rdet::kernels::conv::set_thread_im2col_budget;
use go_n3rdet::ops::conv::ConvEpilogue;
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    #[test]
    fn conv2d_gradients(n in 1usize..3, cin in 1usize..4, cout in 1usize..4, h in 3usize..7, w in 3usize..7,
                        k in 1usize..4, s in 1usize..3, p in 0usize..2, bias in any::<bool>(), tiny_tiles in any::<bool>(), seed in any::<u64>()) {
        prop_assume!(h + 2 * p >= k && w + 2 * p >= k);
        set_thread_im2col_budget(if tiny_tiles { Some(8 * cin * k * k * 3) } else { None });
        let x = rt(&[n, cin, h, w], -1.0, 1.0, seed);
        let wt = rt(&[cout, cin, k, k], -1.0, 1.0, seed ^ 1);
        let b = rt(&[cout], -1.0, 1.0, seed ^ 2);
        if bias {
            check(|t| t[0].conv2d(&t[1], Some(&t[2]), [s, s], [p, p]), vec![x, wt, b]);
        } else {
            check(|t| t[0].conv2d(&t[1], None, [s, s], [p, p]), vec![x, wt]);
        }
        set_thread_im2col_budget(None);
    }

    /// A conv with a per-channel weight scale, a bias and a ReLU in the GEMM's store: the values of
    /// `conv(x, w·s) + b` and `relu`, and gradients to x, w, b and s that match finite differences
    /// (pre-activations kept away from the ReLU's kink).
    #[test]
    fn conv_epilogue_gradients(n in 1usize..3, cin in 1usize..4, cout in 1usize..4, h in 3usize..6, k in 1usize..4,
                               s in 1usize..3, p in 0usize..2, three_d in any::<bool>(), relu in any::<bool>(),
                               seed in any::<u64>()) {
        prop_assume!(h + 2 * p >= k);
        let (xs, ws) = if three_d {
            (vec![n, cin, h, h + 1, h], vec![cout, cin, k, k, k])
        } else {
            (vec![n, cin, h, h + 1], vec![cout, cin, k, k])
        };
        let x = rt(&xs, -1.0, 1.0, seed);
        let wt = rt(&ws, -1.0, 1.0, seed ^ 1);
        let b = rt(&[cout], -0.5, 0.5, seed ^ 2);
        let sc = away_from_zero(&[cout], seed ^ 3);
        fn fused<T: go_n3rdet::Float>(t: &[Tensor<T>], relu: bool, s: usize, p: usize, three_d: bool) -> Tensor<T> {
            let epi = ConvEpilogue { scale: Some(&t[3]), bias: Some(&t[2]), relu };
            if three_d { t[0].conv3d_with(&t[1], epi, [s; 3], [p; 3]) } else { t[0].conv2d_with(&t[1], epi, [s; 2], [p; 2]) }
        }
        fn ops<T: go_n3rdet::Float>(t: &[Tensor<T>], relu: bool, s: usize, p: usize, three_d: bool) -> Tensor<T> {
            let mut per_channel = vec![1; t[1].rank()];
            per_channel[0] = t[1].dim(0);
            let w = t[1].mul(&t[3].reshape(&per_channel));
            let y = if three_d { t[0].conv3d(&w, Some(&t[2]), [s; 3], [p; 3]) } else { t[0].conv2d(&w, Some(&t[2]), [s; 2], [p; 2]) };
            if relu { y.relu() } else { y }
        }
        let inputs = vec![x, wt, b, sc];
        prop_assume!(ops(&inputs, false, s, p, three_d).data().iter().all(|v| v.abs() > 1e-3));
        // the same bits as the ops it fuses, in f64 and in f32 (the packed kernel's store)
        prop_assert_eq!(fused(&inputs, relu, s, p, three_d).to_vec(), ops(&inputs, relu, s, p, three_d).to_vec());
        let i32s: Vec<Tensor<f32>> = inputs.iter().map(|t| t.cast::<f32>()).collect();
        prop_assert_eq!(fused(&i32s, relu, s, p, three_d).to_vec(), ops(&i32s, relu, s, p, three_d).to_vec());
        check(|t| fused(t, relu, s, p, three_d), inputs);
    }

    #[test]
    fn conv3d_and_transpose_gradients(cin in 1usize..3, cout in 1usize..3, d in 2usize..5, k in 1usize..4, s in 1usize..3,
                                      p in 0usize..2, op in 0usize..2, seed in any::<u64>()) {
        prop_assume!(d + 2 * p >= k);
        let x = rt(&[1, cin, d, d + 1, d], -1.0, 1.0, seed);
        let wt = rt(&[cout, cin, k, k, k], -1.0, 1.0, seed ^ 1);
        let b = rt(&[cout], -1.0, 1.0, seed ^ 2);
        check(|t| t[0].conv3d(&t[1], Some(&t[2]), [s, s, s], [p, p, p]), vec![x.clone(), wt, b.clone()]);
        // transposed conv: weight (Cin, Cout, k, k, k)
        let opad = if s > 1 { op } else { 0 };
        prop_assume!((d - 1) * s + k + opad > 2 * p);
        let wt2 = rt(&[cin, cout, k, k, k], -1.0, 1.0, seed ^ 3);
        check(|t| t[0].conv_transpose3d(&t[1], Some(&t[2]), [s, s, s], [p, p, p], [opad, opad, opad]), vec![x, wt2, b]);
    }

    #[test]
    fn pooling_and_resizing(n in 1usize..3, c in 1usize..3, h in 2usize..8, w in 2usize..8, oh in 1usize..10, ow in 1usize..10, seed in any::<u64>()) {
        let x = rt(&[n, c, h, w], -1.0, 1.0, seed);
        check(|t| t[0].max_pool2d(3, 2, 1), vec![x.clone()]);
        check(|t| t[0].max_pool2d(2, 2, 0), vec![x.clone()]);
        check(|t| t[0].upsample_nearest2d(oh, ow), vec![x]);
    }

    #[test]
    fn batch_norm_gradients(n in 1usize..3, c in 1usize..4, s in 2usize..6, seed in any::<u64>()) {
        let x = rt(&[n, c, s, 2], -1.0, 1.0, seed);
        let g = rt(&[c], 0.5, 1.5, seed ^ 1);
        let b = rt(&[c], -0.5, 0.5, seed ^ 2);
        check(|t| t[0].batch_norm_train(&t[1], &t[2], 1e-5).0, vec![x.clone(), g.clone(), b.clone()]);
        check(|t| t[0].batch_norm_train_relu(&t[1], &t[2], 1e-5).0, vec![x.clone(), g.clone(), b.clone()]);
        let rm: Vec<f64> = (0..c).map(|i| 0.1 * i as f64).collect();
        let rv: Vec<f64> = (0..c).map(|i| 0.5 + i as f64).collect();
        check(|t| t[0].batch_norm_eval(&t[1], &t[2], &rm, &rv, 1e-5), vec![x.clone(), g.clone(), b.clone()]);
        check(|t| t[0].channel_affine(&t[1], &t[2]), vec![x, g, b]);
    }

    #[test]
    fn sampling_gradients(n in 1usize..3, c in 1usize..4, h in 2usize..6, w in 2usize..6, p in 1usize..12, seed in any::<u64>()) {
        let map = rt(&[n, c, h, w], -1.0, 1.0, seed);
        // points: integer part in [-1, size], fractional part away from the kinks at integers
        let mut r = go_n3rdet::SeededRng::new(seed ^ 9);
        let pts: Vec<f64> = (0..n * p * 2).map(|i| {
            let size = if i % 2 == 0 { w } else { h } as f64;
            (r.uniform_range(-1.0, size + 1.0)).floor() + r.uniform_range(0.05, 0.95)
        }).collect();
        let pts = Tensor::from_vec(pts, &[n, p, 2]);
        check(|t| t[0].bilinear_sample(&t[1]), vec![map.clone(), pts]);
        let vol = rt(&[n, c, 3, h, w], -1.0, 1.0, seed ^ 4);
        let pts3: Vec<f64> = (0..n * p * 3).map(|i| {
            let size = [w, h, 3][i % 3] as f64;
            (r.uniform_range(-1.0, size + 1.0)).floor() + r.uniform_range(0.05, 0.95)
        }).collect();
        check(|t| t[0].trilinear_sample(&t[1]), vec![vol, Tensor::from_vec(pts3, &[n, p, 3])]);
        // grid_sample in normalised coordinates, both conventions: pixel positions away from the kinks,
        // mapped back through each convention's x = a g + b (a uniform grid could land within eps of one)
        let pix: Vec<f64> = (0..n * 6 * 2).map(|i| {
            let size = if i % 2 == 0 { w } else { h } as f64;
            (r.uniform_range(-1.0, size + 1.0)).floor() + r.uniform_range(0.05, 0.95)
        }).collect();
        for ac in [true, false] {
            let g: Vec<f64> = pix.iter().enumerate().map(|(i, &x)| {
                let size = if i % 2 == 0 { w } else { h } as f64;
                let a = if ac { (size - 1.0) / 2.0 } else { size / 2.0 };
                (x - (size - 1.0) / 2.0) / a
            }).collect();
            check(|t| t[0].grid_sample(&t[1], ac), vec![map.clone(), Tensor::from_vec(g, &[n, 2, 3, 2])]);
        }
    }

    #[test]
    fn multi_view_mean_var_gradients(v in 1usize..4, c in 1usize..4, h in 2usize..6, w in 2usize..6, p in 1usize..10, seed in any::<u64>()) {
        use go_n3rdet::ops::fusion::bilinear_mean_var;
        let maps = rt(&[v, h, w, c], -1.0, 1.0, seed);
        let mut r = go_n3rdet::SeededRng::new(seed ^ 7);
        let pts: Vec<f64> = (0..v * p * 2).map(|i| {
            let size = if i % 2 == 0 { w } else { h } as f64;
            (r.uniform_range(-0.5, size - 0.5)).floor().max(0.0) + r.uniform_range(0.05, 0.95)
        }).collect();
        let valid: Vec<bool> = (0..v * p).map(|_| r.uniform() < 0.7).collect();
        let pts = Tensor::from_vec(pts, &[v, p, 2]);
        // a non-uniform weighting of mean and var so both halves of the output are checked
        let wts = rt(&[p, 2 * c], 0.5, 1.5, seed ^ 3);
        check(|t| bilinear_mean_var(&t[0], &t[1], &valid).0.mul(&wts), vec![maps.clone(), pts.clone()]);
    }

    #[test]
    fn pair_sampling_gradients(v in 1usize..4, c in 1usize..4, h in 2usize..6, w in 2usize..6, n in 1usize..8, seed in any::<u64>()) {
        use go_n3rdet::ops::fusion::bilinear_pairs;
        let maps = rt(&[v, h, w, c], -1.0, 1.0, seed);
        let mut r = go_n3rdet::SeededRng::new(seed ^ 7);
        // points partly outside the map, fractional parts away from the kinks
        let pts: Vec<f64> = (0..v * n * 2).map(|i| {
            let size = if i % 2 == 0 { w } else { h } as f64;
            (r.uniform_range(-1.0, size + 1.0)).floor() + r.uniform_range(0.05, 0.95)
        }).collect();
        let pts = Tensor::from_vec(pts, &[v, n, 2]);
        // up to two views per point, some points twice through the same view (gradients add)
        let mut pairs: Vec<(u32, u32)> = (0..n)
            .flat_map(|j| (0..v).filter(move |i| (i + j) % 2 == 0).take(2).map(move |i| (i as u32, j as u32)))
            .collect();
        pairs.push((0, 0));
        let wts = rt(&[pairs.len(), c], 0.5, 1.5, seed ^ 3);
        check(|t| bilinear_pairs(&t[0], &t[1], &pairs).mul(&wts), vec![maps.clone(), pts.clone()]);
    }
}
