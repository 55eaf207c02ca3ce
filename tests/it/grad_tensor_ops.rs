//! Finite-difference gradient properties (f64) of reductions, shape ops, indexing, scans and matrix products.

use crate::common::*;
use go_n3rdet::autograd::gradcheck::GradcheckOpts;
use go_n3rdet::autograd::recompute;
use go_n3rdet::{SeededRng, Tensor};
use proptest::prelude::*;

fn shape_strategy() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..5, 1..4)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn reductions(shape in shape_strategy(), axis_pick in any::<usize>(), keep in any::<bool>(), seed in any::<u64>()) {
        let x = rt(&shape, -2.0, 2.0, seed);
        let ax = (axis_pick % shape.len()) as isize;
        check(|t| t[0].sum_axis(ax, keep), vec![x.clone()]);
        check(|t| t[0].mean_axis(ax, keep), vec![x.clone()]);
        check(|t| t[0].max_axis(ax, keep), vec![x.clone()]);
        check(|t| t[0].min_axis(ax, keep), vec![x.clone()]);
        check(|t| t[0].sum_all(), vec![x.clone()]);
        check(|t| t[0].mean_all(), vec![x.clone()]);
        let axes: Vec<isize> = (0..shape.len() as isize).filter(|a| (axis_pick >> a) & 1 == 1).collect();
        if !axes.is_empty() {
            check(|t| t[0].sum_axes(&axes, keep), vec![x.clone()]);
            check(|t| t[0].mean_axes(&axes, keep), vec![x.clone()]);
        }
    }

    #[test]
    fn sinusoidal_encoding(n in 1usize..6, d in 1usize..4, l in 0usize..11, seed in any::<u64>()) {
        // The central difference's truncation error is f'''·eps²/6, and f''' grows as 2^(3(L-1)): at L = 10 and
        // the default eps 1e-6 it reached 1e-5 to 2e-4 relative (a CI failure). eps 1e-7 keeps it near 1e-7,
        // and the rounding error (|f|·1e-16/eps) stays near 1e-8.
        let x = rt(&[n, d], -0.3, 0.3, seed);
        let opts = GradcheckOpts { eps: 1e-7, ..GradcheckOpts::default() };
        check_with(|t| t[0].sinusoidal_encoding(l), vec![x], opts);
    }

    #[test]
    fn shape_ops(shape in prop::collection::vec(1usize..4, 2..5), seed in any::<u64>()) {
        let x = rt(&shape, -2.0, 2.0, seed);
        let rank = shape.len();
        let mut perm: Vec<usize> = (0..rank).collect();
        SeededRng::new(seed).shuffle(&mut perm);
        check(|t| t[0].permute(&perm), vec![x.clone()]);
        check(|t| t[0].transpose(0, -1), vec![x.clone()]);
        check(|t| t[0].reshape(&[usize::MAX]).mul(&t[0].reshape(&[usize::MAX])), vec![x.clone()]);
        let len = shape[1];
        let start = (seed as usize) % len;
        check(|t| t[0].narrow(1, start, len - start), vec![x.clone()]);
        let pads: Vec<(usize, usize)> = (0..rank).map(|i| ((seed as usize >> i) % 2, (seed as usize >> (i + 3)) % 3)).collect();
        check(|t| t[0].pad(&pads, 0.5), vec![x.clone()]);
        let y = rt(&shape, -1.0, 1.0, seed ^ 1);
        let mut zs = shape.clone();
        zs[1] += 1;
        let z = rt(&zs, -1.0, 1.0, seed ^ 2);
        check(|t| Tensor::concat(&[t[0].clone(), t[1].clone(), t[2].clone()], 1), vec![x.clone(), y.clone(), z]);
        check(|t| Tensor::stack(&[t[0].clone(), t[1].clone()], rank), vec![x.clone(), y.clone()]);
        let mut es = shape.clone();
        es.insert(0, 2);
        check(|t| t[0].expand(&es), vec![x.clone()]);
    }

    #[test]
    fn indexing(rows in 1usize..6, cols in 1usize..5, k in 1usize..7, seed in any::<u64>()) {
        let x = rt(&[rows, cols], -2.0, 2.0, seed);
        let mut r = SeededRng::new(seed);
        let idx: Vec<usize> = (0..k).map(|_| r.below(rows)).collect();
        check(|t| t[0].index_select(0, &idx), vec![x.clone()]);
        let gidx: Vec<usize> = (0..k * cols).map(|_| r.below(rows)).collect();
        check(|t| t[0].gather(0, &gidx, &[k, cols]), vec![x.clone()]);
        let src = rt(&[k, cols], -1.0, 1.0, seed ^ 3);
        check(|t| t[0].scatter_add(0, &gidx, &t[1]), vec![x.clone(), src]);
    }

    #[test]
    fn scans(shape in shape_strategy(), axis_pick in any::<usize>(), excl in any::<bool>(), seed in any::<u64>()) {
        let x = away_from_zero(&shape, seed);
        let ax = (axis_pick % shape.len()) as isize;
        check(|t| t[0].cumsum(ax, excl), vec![x.clone()]);
        check(|t| t[0].cumprod(ax, excl), vec![x.clone()]);
    }

    #[test]
    fn checkpointed_function(m in 1usize..4, k in 1usize..5, n in 1usize..4, seed in any::<u64>()) {
        // recomputation in backward: x, w -> tanh(x w) * x[:, :1] summed over a row, through `checkpoint`
        let x = rt(&[m, k], -1.0, 1.0, seed);
        let w = rt(&[k, n], -1.0, 1.0, seed ^ 1);
        let f = |t: &[Tensor<f64>]| t[0].matmul(&t[1]).tanh().mul(&t[0].narrow(1, 0, 1)).sum_axis(1, false);
        check(|t| recompute(t, f), vec![x.clone(), w.clone()]);
        // the same gradients as without checkpointing, and no gradient asked of an input that needs none
        let (xl, wl) = (x.with_grad(), w.clone());
        f(&[xl.clone(), wl.clone()]).sum_all().backward();
        let (xc, wc) = (x.with_grad(), w.clone());
        recompute(&[xc.clone(), wc.clone()], f).sum_all().backward();
        prop_assert!(xl.grad().unwrap().max_abs_diff(&xc.grad().unwrap()) <= 1e-14);
        prop_assert!(wc.grad().is_none());
    }

    #[test]
    fn matrix_products(b in 1usize..4, m in 1usize..5, k in 1usize..6, n in 1usize..5, bias in any::<bool>(), seed in any::<u64>()) {
        let a = rt(&[m, k], -1.0, 1.0, seed);
        let w = rt(&[k, n], -1.0, 1.0, seed ^ 1);
        check(|t| t[0].matmul(&t[1]), vec![a.clone(), w.clone()]);
        let ab = rt(&[b, m, k], -1.0, 1.0, seed ^ 2);
        let wb = rt(&[b, k, n], -1.0, 1.0, seed ^ 3);
        check(|t| t[0].matmul(&t[1]), vec![ab.clone(), wb]);
        check(|t| t[0].matmul(&t[1]), vec![ab.clone(), w]);
        let lw = rt(&[n, k], -1.0, 1.0, seed ^ 4);
        let lb = rt(&[n], -1.0, 1.0, seed ^ 5);
        if bias {
            check(|t| t[0].linear(&t[1], Some(&t[2])), vec![ab, lw, lb]);
        } else {
            check(|t| t[0].linear(&t[1], None), vec![ab, lw]);
        }
    }
}

#[test]
fn cumprod_gradient_is_exact_with_zeros() {
    // x contains an exact zero: the division-free rule must still give the true gradient
    let x = Tensor::<f64>::from_f64s(&[2.0, 0.0, 3.0, -1.5], &[4]);
    for excl in [false, true] {
        check(|t| t[0].cumprod(0, excl), vec![x.clone()]);
    }
    let y = x.cumprod(0, false).to_vec();
    assert_eq!(y, vec![2.0, 0.0, 0.0, 0.0]);
    assert_eq!(x.cumprod(0, true).to_vec(), vec![1.0, 2.0, 0.0, 0.0]);
    assert_eq!(x.cumsum(0, true).to_vec(), vec![0.0, 2.0, 2.0, 5.0]);
}

#[test]
fn max_and_min_send_the_gradient_to_the_first_tie() {
    let x = Tensor::<f64>::from_f64s(&[1.0, 3.0, 3.0, -2.0, -2.0, 0.0], &[2, 3]).with_grad();
    x.max_axis(1, false).sum_all().backward();
    assert_eq!(
        x.grad().unwrap().to_vec(),
        vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    );
    x.zero_grad();
    x.min_axis(1, false).sum_all().backward();
    assert_eq!(
        x.grad().unwrap().to_vec(),
        vec![1.0, 0.0, 0.0, 1.0, 0.0, 0.0]
    );
    assert_eq!(x.argmax_axis(1), vec![1, 2]);
}

#[test]
fn no_grad_ops_sort_topk_searchsorted() {
    let x = Tensor::<f32>::from_f64s(&[3.0, 1.0, 2.0, 1.0, 5.0, 0.5], &[2, 3]);
    assert_eq!(x.argsort(false), vec![1, 2, 0, 2, 0, 1]);
    assert_eq!(x.sort(true).to_vec(), vec![3.0, 2.0, 1.0, 5.0, 1.0, 0.5]);
    let (v, i) = Tensor::<f64>::from_f64s(&[0.1, 0.9, 0.5, 0.9], &[4]).topk(3);
    assert_eq!(v.to_vec(), vec![0.9, 0.9, 0.5]);
    assert_eq!(i, vec![1, 3, 2]); // ties keep index order
    let cdf = Tensor::<f64>::from_f64s(&[0.0, 0.25, 0.5, 0.5, 1.0], &[5]);
    let u = Tensor::<f64>::from_f64s(&[0.0, 0.3, 0.5, 1.0, 1.5], &[5]);
    assert_eq!(cdf.searchsorted(&u, false), vec![0, 2, 2, 4, 5]);
    assert_eq!(cdf.searchsorted(&u, true), vec![1, 2, 4, 5, 5]);
}

#[test]
fn sinusoidal_encoding_matches_its_formula() {
    // [x, sin(2^k x_j), sin(2^k x_j + pi/2)], k-major, checked against direct sin calls in f64
    let x = Tensor::<f64>::from_f64s(&[0.3, -2.7, 3.1, 1e-3, 2.9, -0.4], &[2, 3]);
    let l = 10;
    let e = x.sinusoidal_encoding(l);
    assert_eq!(e.shape(), [2, 3 + 6 * l]);
    for r in 0..2 {
        for j in 0..3 {
            let xv = x.at(&[r, j]);
            assert_eq!(e.at(&[r, j]), xv);
            for k in 0..l {
                let a = 2f64.powi(k as i32) * xv;
                let s = e.at(&[r, 3 + 3 * k + j]);
                let c = e.at(&[r, 3 + 3 * l + 3 * k + j]);
                assert!((s - a.sin()).abs() < 1e-12, "sin k={k}: {s} vs {}", a.sin());
                assert!((c - (a + std::f64::consts::FRAC_PI_2).sin()).abs() < 1e-12);
            }
        }
    }
}
