//! Finite-difference gradient properties (f64) of the elementwise ops, with broadcasting.

use crate::common::*;
use go_n3rdet::Tensor;
use proptest::prelude::*;

fn shape_strategy() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..4, 1..4)
}

/// A shape that broadcasts against `s`: some axes set to 1, maybe leading axes dropped.
fn broadcast_of(s: &[usize], mask: u8, drop: usize) -> Vec<usize> {
    let d = drop.min(s.len() - 1);
    s[d..]
        .iter()
        .enumerate()
        .map(|(i, &v)| if mask >> i & 1 == 1 { 1 } else { v })
        .collect()
}

type Unary = fn(&Tensor<f64>) -> Tensor<f64>;

fn unary_ops() -> Vec<(&'static str, Unary, bool)> {
    // (name, op, needs positive input)
    vec![
        ("neg", |x| x.neg(), false),
        ("exp", |x| x.exp(), false),
        ("log", |x| x.log(), true),
        ("sqrt", |x| x.sqrt(), true),
        ("powf", |x| x.powf(2.5), true),
        ("abs", |x| x.abs(), false),
        ("relu", |x| x.relu(), false),
        ("sigmoid", |x| x.sigmoid(), false),
        ("tanh", |x| x.tanh(), false),
        ("sin", |x| x.sin(), false),
        ("cos", |x| x.cos(), false),
        ("softplus", |x| x.softplus(), false),
        ("clamp", |x| x.clamp(-0.7, 0.9), false),
        ("add_scalar", |x| x.add_scalar(1.5), false),
        ("mul_scalar", |x| x.mul_scalar(-2.5), false),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn unary_gradients(shape in shape_strategy(), seed in any::<u64>()) {
        for (name, op, positive) in unary_ops() {
            let mut x = away_from_zero(&shape, seed);
            if positive {
                x = x.abs();
            }
            if name == "clamp" {
                // keep away from the clamp bounds
                let v: Vec<f64> = x.data().iter().map(|&v| if (v + 0.7).abs() < 0.05 || (v - 0.9).abs() < 0.05 { v + 0.2 } else { v }).collect();
                x = Tensor::from_vec(v, &shape);
            }
            let r = std::panic::catch_unwind(|| check(|t| op(&t[0]), vec![x.clone()]));
            prop_assert!(r.is_ok(), "op {} failed", name);
        }
    }

    #[test]
    fn binary_gradients_broadcast(shape in shape_strategy(), mask in any::<u8>(), drop in 0usize..2, swap in any::<bool>(), seed in any::<u64>()) {
        let bs = broadcast_of(&shape, mask, drop);
        let (sa, sb) = if swap { (bs.clone(), shape.clone()) } else { (shape.clone(), bs.clone()) };
        let a = away_from_zero(&sa, seed);
        let b = away_from_zero(&sb, seed ^ 0x5555);
        check(|t| t[0].add(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].sub(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].mul(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].div(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].maximum(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].minimum(&t[1]), vec![a.clone(), b.clone()]);
        check(|t| t[0].abs().add_scalar(0.5).pow(&t[1]), vec![a.clone(), b.clone()]);
        // add_relu takes two tensors of one shape, kept away from the kink at a + b = 0
        let c = away_from_zero(&sa, seed ^ 0x3333);
        let c: Vec<f64> = a.data().iter().zip(c.data()).map(|(&x, &y)| if (x + y).abs() < 0.05 { y + 0.2 } else { y }).collect();
        let c = Tensor::from_vec(c, &sa);
        check(|t| t[0].add_relu(&t[1]), vec![a.clone(), c]);
        let cond = rt(&sa, -1.0, 1.0, seed ^ 7).gt_mask(&Tensor::scalar(0.0));
        check(|t| Tensor::where_cond(&cond, &t[0], &t[1]), vec![a.clone(), b.clone()]);
    }
}

#[test]
fn elementwise_values_match_formulas_in_f32_and_f64() {
    let x = [-3.0f64, -0.5, 0.0, 0.25, 2.0, 30.0];
    let t64 = Tensor::<f64>::from_f64s(&x, &[6]);
    let t32 = Tensor::<f32>::from_f64s(&x, &[6]);
    let sp: Vec<f64> = x
        .iter()
        .map(|&v| if v > 20.0 { v } else { (1.0 + v.exp()).ln() })
        .collect();
    for (a, b) in t64.softplus().to_vec().iter().zip(&sp) {
        assert!((a - b).abs() < 1e-12);
    }
    for (a, b) in t32.softplus().to_vec().iter().zip(&sp) {
        assert!((*a as f64 - b).abs() < 1e-5);
    }
    let sg: Vec<f64> = x.iter().map(|&v| 1.0 / (1.0 + (-v).exp())).collect();
    for (a, b) in t32.sigmoid().to_vec().iter().zip(&sg) {
        assert!((*a as f64 - b).abs() < 1e-6);
    }
    assert_eq!(t64.relu().to_vec(), vec![0.0, 0.0, 0.0, 0.25, 2.0, 30.0]);
    assert_eq!(
        t64.clamp(-1.0, 1.0).to_vec(),
        vec![-1.0, -0.5, 0.0, 0.25, 1.0, 1.0]
    );
    // broadcasting shape and values: (2,1) + (3) -> (2,3)
    let a = Tensor::<f32>::from_f64s(&[1.0, 2.0], &[2, 1]);
    let b = Tensor::<f32>::from_f64s(&[10.0, 20.0, 30.0], &[3]);
    let c = a.add(&b);
    assert_eq!(c.shape(), [2, 3]);
    assert_eq!(c.to_vec(), vec![11.0, 21.0, 31.0, 12.0, 22.0, 32.0]);
}
