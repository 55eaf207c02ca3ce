//! Bit-for-bit determinism across thread counts and runs.

use crate::common::*;
use go_n3rdet::Tensor;

/// conv2d -> batch norm -> relu -> conv3d -> bilinear sampling -> sum, forward and backward. Returns the
/// output, the loss and every parameter gradient.
fn small_net(seed: u64) -> Vec<Tensor<f32>> {
    let f = |t: Tensor<f64>| t.cast::<f32>();
    let x = f(rt(&[2, 3, 24, 30], -1.0, 1.0, seed)).with_grad();
    let w1 = f(rt(&[16, 3, 3, 3], -0.3, 0.3, seed + 1)).with_grad();
    let b1 = f(rt(&[16], -0.1, 0.1, seed + 2)).with_grad();
    let gamma = f(rt(&[16], 0.5, 1.5, seed + 3)).with_grad();
    let beta = f(rt(&[16], -0.2, 0.2, seed + 4)).with_grad();
    let w3 = f(rt(&[8, 4, 3, 3, 3], -0.2, 0.2, seed + 5)).with_grad();
    let h = x.conv2d(&w1, Some(&b1), [2, 2], [1, 1]); // (2,16,12,15)
    let (h, _) = h.batch_norm_train(&gamma, &beta, 1e-5);
    let h = h.relu();
    // view channels as depth: (2, 4, 4, 12, 15)
    let v = h.reshape(&[2, 4, 4, 12, 15]);
    let v = v.conv3d(&w3, None, [1, 1, 1], [1, 1, 1]); // (2, 8, 4, 12, 15)
    let m = v.reshape(&[2, 32, 12, 15]);
    let pts = f(rt(&[2, 500, 2], -1.0, 15.0, seed + 6)).with_grad();
    let s = m.bilinear_sample(&pts);
    let loss = s.mul(&s).sum_all();
    loss.backward();
    let mut out = vec![s.detach(), loss.detach()];
    for p in [&x, &w1, &b1, &gamma, &beta, &w3, &pts] {
        out.push(p.grad().expect("every input gets a gradient"));
    }
    out
}

#[test]
fn small_network_is_bit_identical_with_1_and_2_threads() {
    let a = in_pool(1, || small_net(11));
    let b = in_pool(2, || small_net(11));
    let c = in_pool(2, || small_net(11));
    for (i, ((x, y), z)) in a.iter().zip(&b).zip(&c).enumerate() {
        assert!(x.bit_eq(y), "tensor {i} differs between 1 and 2 threads");
        assert!(y.bit_eq(z), "tensor {i} differs between two runs");
    }
    // and the check is not vacuous: another seed gives other bits
    let d = in_pool(2, || small_net(12));
    assert!(!a[1].bit_eq(&d[1]));
}

#[test]
fn faer_gemm_is_bit_identical_sequential_and_parallel() {
    use go_n3rdet::kernels::gemm::gemm;
    for (i, &(m, n, k)) in [
        (1, 1, 1),
        (17, 33, 65),
        (255, 257, 129),
        (64, 3000, 576),
        (513, 7, 1031),
        (1000, 1000, 300),
        // vector products with a long reduction (a 1-output linear layer's weight gradient)
        (1, 93, 40000),
        (77, 1, 30000),
        // long reductions into a small output, split along k (a linear layer's weight gradient)
        (64, 101, 33213),
        (7, 17, 8193),
    ]
    .iter()
    .enumerate()
    {
        let a = rt(&[m, k], -1.0, 1.0, i as u64).cast::<f32>();
        let b = rt(&[k, n], -1.0, 1.0, 9 + i as u64).cast::<f32>();
        let mut seq = vec![0.0f32; m * n];
        let mut par = vec![0.0f32; m * n];
        in_pool(1, || {
            gemm(
                m,
                n,
                k,
                a.data(),
                false,
                b.data(),
                false,
                &mut seq,
                false,
                1.0,
                faer::Par::Seq,
            )
        });
        in_pool(2, || {
            gemm(
                m,
                n,
                k,
                a.data(),
                false,
                b.data(),
                false,
                &mut par,
                false,
                1.0,
                faer::Par::rayon(2),
            )
        });
        assert!(
            seq.iter()
                .zip(&par)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "shape {m}x{n}x{k} differs"
        );
        // transposed operands and accumulation too
        let mut s2 = seq.clone();
        let mut p2 = par.clone();
        gemm(
            m,
            n,
            k,
            a.transpose(0, 1).data(),
            true,
            b.data(),
            false,
            &mut s2,
            true,
            0.5,
            faer::Par::Seq,
        );
        in_pool(2, || {
            gemm(
                m,
                n,
                k,
                a.transpose(0, 1).data(),
                true,
                b.data(),
                false,
                &mut p2,
                true,
                0.5,
                faer::Par::rayon(2),
            )
        });
        assert!(
            s2.iter().zip(&p2).all(|(x, y)| x.to_bits() == y.to_bits()),
            "accumulating {m}x{n}x{k} differs"
        );
    }
}
