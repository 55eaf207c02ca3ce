//! Semantics of the autodiff graph: accumulation, no_grad, detach, frozen inputs, release after backward.

use crate::common::rt;
use go_n3rdet::{Tensor, no_grad};

fn t(v: &[f64], s: &[usize]) -> Tensor<f64> {
    Tensor::from_f64s(v, s)
}

#[test]
fn gradient_accumulates_when_a_value_is_used_twice() {
    let x = t(&[1.0, 2.0, 3.0], &[3]).with_grad();
    // y = x*x + 3x  =>  dy/dx = 2x + 3
    let y = x.mul(&x).add(&x.mul_scalar(3.0)).sum_all();
    y.backward();
    assert_eq!(x.grad().unwrap().to_vec(), vec![5.0, 7.0, 9.0]);
    // a second backward through a fresh graph adds to the stored gradient
    x.sum_all().backward();
    assert_eq!(x.grad().unwrap().to_vec(), vec![6.0, 8.0, 10.0]);
    x.zero_grad();
    assert!(x.grad().is_none());
}

#[test]
fn diamond_graph_gets_the_sum_of_both_paths() {
    let x = t(&[0.5], &[1]).with_grad();
    let a = x.exp();
    let b = x.sin();
    let y = a.mul(&b).sum_all(); // d/dx e^x sin x = e^x (sin x + cos x)
    y.backward();
    let want = 0.5f64.exp() * (0.5f64.sin() + 0.5f64.cos());
    assert!((x.grad().unwrap().item() - want).abs() < 1e-14);
}

#[test]
fn no_grad_and_detach_stop_recording() {
    let x = t(&[1.0, 2.0], &[2]).with_grad();
    let y = no_grad(|| x.mul_scalar(2.0));
    assert!(!y.requires_grad());
    let z = x.detach().mul(&x).sum_all();
    z.backward();
    // only the non-detached factor contributes: d/dx (c * x) = c
    assert_eq!(x.grad().unwrap().to_vec(), vec![1.0, 2.0]);
    assert!(go_n3rdet::autograd::is_grad_enabled());
}

#[test]
fn frozen_inputs_get_no_gradient_and_no_node() {
    let frozen = t(&[1.0, 2.0], &[2]);
    let trainable = t(&[3.0, 4.0], &[2]).with_grad();
    // a chain of ops on the frozen value alone builds no graph at all
    let f = frozen.exp().mul_scalar(2.0).sin();
    assert!(!f.requires_grad());
    let y = f.mul(&trainable).sum_all();
    y.backward();
    assert!(frozen.grad().is_none());
    assert_eq!(trainable.grad().unwrap().shape(), [2]);
}

#[test]
fn graph_buffers_are_released_after_backward() {
    let x = t(&[1.0; 1000], &[1000]).with_grad();
    let big = x.mul_scalar(2.0); // its backward saves nothing big, but sin saves its input
    let e = big.sin();
    // exp's backward reads only its output: its input is not kept by the graph (edges hold no data)
    let only_edge = e.mul_scalar(3.0);
    let y = only_edge.exp().sum_all();
    // while the graph is alive, `big` is also held by sin's backward closure, `only_edge` by nothing
    assert!(big.handle_count() >= 2);
    assert_eq!(only_edge.handle_count(), 1);
    y.backward();
    // after backward the closures are gone: only our own handle keeps `big` alive
    assert_eq!(big.handle_count(), 1);
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| y.backward()));
    assert!(
        r.is_err(),
        "a second backward through a released graph must fail loudly"
    );
}

#[test]
fn the_op_profile_counts_this_threads_ops_and_changes_no_value() {
    use go_n3rdet::autograd::profile;
    let run = || {
        let x = rt(&[4, 5], -1.0, 1.0, 3).with_grad();
        let y = x.mul(&x).sum_all();
        y.backward();
        (y.item(), x.grad().unwrap().to_vec())
    };
    let plain = run();
    profile::start();
    let profiled = run();
    // ops on another thread while this one profiles are not this thread's
    std::thread::spawn(|| rt(&[3], 0.0, 1.0, 1).exp())
        .join()
        .unwrap();
    let times = profile::stop();
    assert_eq!(plain, profiled, "profiling changed a value");
    let get = |name: &str| times.iter().find(|(n, _)| *n == name).map(|(_, t)| *t);
    let (mul, sum) = (get("mul").unwrap(), get("sum").unwrap());
    assert_eq!((mul.calls, sum.calls), (1, 1));
    assert!(mul.backward > 0.0 && sum.backward > 0.0 && mul.forward >= 0.0);
    assert!(get("exp").is_none(), "another thread's op was charged here");
    assert!(get("(gradient sums)").is_some_and(|t| t.backward > 0.0));
    // sorted by total time, and nothing is collected after stop
    let total = |t: &profile::OpTime| t.forward + t.backward;
    assert!(times.windows(2).all(|w| total(&w[0].1) >= total(&w[1].1)));
    run();
    assert!(profile::stop().is_empty());
    let table = profile::table(&times, 1);
    assert!(table.lines().any(|l| l.starts_with("| mul | ")), "{table}");
}
