//! The packed f32 GEMM (`kernels::gemm`) at awkward shapes against an f64 naive product and faer, every
//! transpose combination, strided output, the fused epilogue, both microkernels, 1 vs 2 threads, and a B whose
//! rows are generated on the fly.

use crate::common::in_pool;
use faer::linalg::matmul::matmul;
use faer::mat::{MatMut, MatRef};
use faer::{Accum, Par};
use go_n3rdet::kernels::gemm::{
    Epilogue, KC, Kernel, PackedA, Rhs, RowSource, View, gemm_packed, gemm_prepacked,
};

/// Deterministic values in [-1, 1).
fn values(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// op(X)(i, j) for X stored row-major as (rows x cols), or as its transpose when `t`.
fn at(x: &[f32], rows: usize, cols: usize, t: bool, i: usize, j: usize) -> f64 {
    if t {
        x[j * rows + i] as f64
    } else {
        x[i * cols + j] as f64
    }
}

struct Case {
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    ldc: usize,
    acc: bool,
    alpha: f32,
}

/// Runs `kernel` on a case and checks every element against the f64 product within a k-scaled tolerance;
/// returns C.
fn run_case(kernel: Kernel, c: &Case, epi_bias: Option<&[f32]>, relu: bool) -> Vec<f32> {
    let a = values(c.m * c.k, 1 + c.m as u64);
    let b = values(c.k * c.n, 2 + c.n as u64);
    let c0 = values(c.m.saturating_sub(1) * c.ldc + c.n, 3);
    let mut out = c0.clone();
    gemm_packed(
        kernel,
        c.m,
        c.n,
        c.k,
        c.alpha,
        View::row_major(&a, c.m, c.k, c.ta),
        View::row_major(&b, c.k, c.n, c.tb),
        &mut out,
        c.ldc,
        c.acc,
        Epilogue {
            bias: epi_bias,
            relu,
        },
        true,
    );
    let tol = 1e-6 * (c.k as f64 + 4.0);
    for i in 0..c.m {
        for j in 0..c.n {
            let mut want: f64 = (0..c.k)
                .map(|p| at(&a, c.m, c.k, c.ta, i, p) * at(&b, c.k, c.n, c.tb, p, j))
                .sum::<f64>()
                * c.alpha as f64;
            if c.acc {
                want += c0[i * c.ldc + j] as f64;
            }
            want += epi_bias.map_or(0.0, |bb| bb[i] as f64);
            if relu {
                want = want.max(0.0);
            }
            let got = out[i * c.ldc + j] as f64;
            assert!(
                (got - want).abs() <= tol * (1.0 + want.abs()),
                "{kernel:?} m{} n{} k{} ta{} tb{} acc{} at ({i},{j}): {got} vs {want}",
                c.m,
                c.n,
                c.k,
                c.ta,
                c.tb,
                c.acc
            );
        }
        // the gap between rows of a strided C is untouched
        for j in c.n..c.ldc.min(out.len() - i * c.ldc) {
            assert_eq!(
                out[i * c.ldc + j].to_bits(),
                c0[i * c.ldc + j].to_bits(),
                "padding written"
            );
        }
    }
    out
}

const AWKWARD: [usize; 4] = [1, 7, 17, 33];

#[test]
fn packed_gemm_matches_f64_at_awkward_shapes_and_transposes() {
    let kernels = Kernel::supported();
    if kernels.is_empty() {
        eprintln!("no AVX2/AVX-512 on this CPU: the packed GEMM is not used, nothing to test");
        return;
    }
    for &kernel in &kernels {
        for &m in &AWKWARD {
            for &n in &AWKWARD {
                for &k in &AWKWARD {
                    for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                        let acc = (m + n + k) % 2 == 0;
                        let ldc = n + (m % 3);
                        let case = Case {
                            m,
                            n,
                            k,
                            ta,
                            tb,
                            ldc,
                            acc,
                            alpha: 0.75,
                        };
                        run_case(kernel, &case, None, false);
                    }
                }
            }
        }
    }
}

#[test]
fn packed_gemm_crosses_k_blocks_and_column_chunks_with_epilogue() {
    for kernel in Kernel::supported() {
        // k over two KC blocks, n over the 480-column chunk, m over several row panels, plus the narrow path
        for (m, n, k) in [
            (37, 517, KC + 33),
            (100, 33, 2 * KC + 1),
            (70, 5, 300),
            (5, 70, 19),
        ] {
            let bias = values(m, 9);
            for (ta, tb) in [(false, false), (true, true)] {
                let case = Case {
                    m,
                    n,
                    k,
                    ta,
                    tb,
                    ldc: n + 3,
                    acc: true,
                    alpha: 1.0,
                };
                run_case(kernel, &case, Some(&bias), true);
                run_case(kernel, &case, None, false);
            }
        }
    }
}

#[test]
fn packed_gemm_agrees_with_faer() {
    for kernel in Kernel::supported() {
        for (m, n, k) in [(33, 17, 7), (64, 300, 576), (17, 1, 33), (1, 33, 17)] {
            let a = values(m * k, 4);
            let b = values(k * n, 5);
            let mut ours = vec![0.0f32; m * n];
            gemm_packed(
                kernel,
                m,
                n,
                k,
                1.0,
                View::row_major(&a, m, k, false),
                View::row_major(&b, k, n, false),
                &mut ours,
                n,
                false,
                Epilogue::default(),
                false,
            );
            let mut theirs = vec![0.0f32; m * n];
            matmul(
                MatMut::from_row_major_slice_mut(&mut theirs, m, n),
                Accum::Replace,
                MatRef::from_row_major_slice(&a, m, k),
                MatRef::from_row_major_slice(&b, k, n),
                1.0f32,
                Par::Seq,
            );
            for (x, y) in ours.iter().zip(&theirs) {
                assert!(
                    (x - y).abs() <= 2e-6 * k as f32,
                    "{kernel:?} {m}x{n}x{k}: {x} vs faer {y}"
                );
            }
        }
    }
}

#[test]
fn packed_gemm_bits_independent_of_threads_and_kernel() {
    let kernels = Kernel::supported();
    let (m, n, k) = (150, 1100, KC + 100);
    let a = values(m * k, 6);
    let b = values(k * n, 7);
    let run = |kernel: Kernel, parallel: bool| {
        let mut c = values(m * n, 8);
        gemm_packed(
            kernel,
            m,
            n,
            k,
            1.0,
            View::row_major(&a, m, k, false),
            View::row_major(&b, k, n, true),
            &mut c,
            n,
            true,
            Epilogue::default(),
            parallel,
        );
        c
    };
    let mut results = Vec::new();
    for &kernel in &kernels {
        let one = in_pool(1, || run(kernel, false));
        let two = in_pool(2, || run(kernel, true));
        assert!(
            one.iter()
                .zip(&two)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{kernel:?}: 1 vs 2 threads"
        );
        results.push(one);
    }
    // both kernels sum every element in the same order, so they agree bit for bit
    for r in &results[1..] {
        assert!(
            r.iter()
                .zip(&results[0])
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "AVX-512 vs AVX2 bits"
        );
    }
}

/// A stored row-major matrix served row piece by row piece, counting the elements asked for.
struct Served<'a> {
    data: &'a [f32],
    cols: usize,
    asked: std::sync::atomic::AtomicUsize,
}

impl RowSource for Served<'_> {
    fn row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [f32]) {
        self.asked
            .fetch_add(cols.len(), std::sync::atomic::Ordering::Relaxed);
        dst.copy_from_slice(&self.data[r * self.cols + cols.start..r * self.cols + cols.end]);
    }
}

#[test]
fn generated_b_gives_the_bits_of_the_stored_b() {
    // shapes that cut the generated rows into partial ranges: k across two k blocks with a ragged
    // generation block, n across column chunks with a partial last panel, and tiny ones
    for (m, n, k) in [
        (37, 1000, KC + 21),
        (12, 33, 17),
        (5, 7, 1),
        (64, 481, 2 * KC),
    ] {
        for &kernel in &Kernel::supported() {
            for transposed in [false, true] {
                // B (k x n) stored row-major, or as the transpose S (n x k) of the generated matrix
                let b = values(k * n, 11);
                let a = values(m * k, 12);
                let pa = PackedA::new(kernel, m, k, 1.0, View::row_major(&a, m, k, false));
                let view = View::row_major(&b, k, n, transposed);
                let src = Served {
                    data: &b,
                    cols: if transposed { k } else { n },
                    asked: 0.into(),
                };
                let generated = if transposed {
                    Rhs::RowsTransposed(&src)
                } else {
                    Rhs::Rows(&src)
                };
                for threads in [1, 2] {
                    let run = |rhs: Rhs| {
                        let mut c = values(m * n, 13);
                        let epi = Epilogue::default();
                        in_pool(threads, || {
                            gemm_prepacked(&pa, n, rhs, &mut c, n, true, epi, threads > 1)
                        });
                        c
                    };
                    let (want, got) = (run(Rhs::View(view)), run(generated));
                    let same = want
                        .iter()
                        .zip(&got)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(
                        same,
                        "{kernel:?} {m}x{n}x{k} transposed {transposed}, {threads} threads"
                    );
                }
                // every element of B was generated at least once (per row block of C)
                assert!(src.asked.into_inner() >= k * n);
            }
        }
    }
}

/// A stored B whose column groups have zero rows, served with the rows each range of columns needs
/// (`RowSource::live_rows`): exactly the rows with a non-zero entry in those columns.
struct Sparse<'a> {
    data: &'a [f32],
    cols: usize,
}

impl RowSource for Sparse<'_> {
    fn row(&self, r: usize, cols: std::ops::Range<usize>, dst: &mut [f32]) {
        dst.copy_from_slice(&self.data[r * self.cols + cols.start..r * self.cols + cols.end]);
    }

    fn live_rows(
        &self,
        cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        live: &mut Vec<u32>,
    ) -> bool {
        live.clear();
        for (i, r) in rows.enumerate() {
            let row = &self.data[r * self.cols + cols.start..r * self.cols + cols.end];
            if row.iter().any(|&v| v != 0.0) {
                live.push(i as u32);
            }
        }
        true
    }
}

#[test]
fn skipped_zero_rows_give_the_bits_of_the_full_sum() {
    // B's columns fall in groups of 7 (not a tile's width, so most tiles mix groups); group g has zeros in
    // the rows r with r % 9 in a set that depends on g (a conv's padding taps), and the columns of group 5
    // are zero throughout (a tile of only those columns sums nothing). k crosses k blocks; n ends in a
    // partial tile; m in a partial row panel.
    let zero = |g: usize, r: usize| {
        g % 6 == 5 || (g % 3 == 1 && r % 9 < 3) || (g % 3 == 2 && r.is_multiple_of(3))
    };
    for (m, n, k) in [(37, 300, KC + 21), (12, 33, 17), (64, 97, 2 * KC + 9)] {
        for &kernel in &Kernel::supported() {
            let mut b = values(k * n, 21);
            for r in 0..k {
                for j in 0..n {
                    if zero(j / 7, r) {
                        b[r * n + j] = 0.0;
                    }
                }
            }
            let a = values(m * k, 22);
            let pa = PackedA::new(kernel, m, k, 1.0, View::row_major(&a, m, k, false));
            let src = Sparse { data: &b, cols: n };
            for (acc, threads) in [(false, 1), (true, 2)] {
                let bias = values(m, 23);
                let run = |rhs: Rhs| {
                    let mut c = values(m * n, 24);
                    let epi = Epilogue {
                        bias: Some(&bias),
                        relu: true,
                    };
                    in_pool(threads, || {
                        gemm_prepacked(&pa, n, rhs, &mut c, n, acc, epi, threads > 1)
                    });
                    c
                };
                let view = View::row_major(&b, k, n, false);
                let (want, got) = (run(Rhs::View(view)), run(Rhs::Rows(&src)));
                let differ = want
                    .iter()
                    .zip(&got)
                    .filter(|(x, y)| x.to_bits() != y.to_bits())
                    .count();
                assert_eq!(
                    differ, 0,
                    "{kernel:?} {m}x{n}x{k}, acc {acc}, {threads} threads"
                );
            }
        }
    }
}

/// A source that lists a step past the k block it is asked about.
struct Lying;

impl RowSource for Lying {
    fn row(&self, _r: usize, _cols: std::ops::Range<usize>, dst: &mut [f32]) {
        dst.fill(1.0);
    }

    fn live_rows(
        &self,
        _cols: std::ops::Range<usize>,
        rows: std::ops::Range<usize>,
        live: &mut Vec<u32>,
    ) -> bool {
        live.clear();
        live.push(rows.len() as u32);
        true
    }
}

#[test]
fn a_live_step_past_the_k_block_is_refused() {
    // the microkernel would read A and B past their panels: the GEMM checks the safe trait's answer
    let (m, n, k) = (12, 32, 40);
    let a = values(m * k, 31);
    for &kernel in &Kernel::supported() {
        let pa = PackedA::new(kernel, m, k, 1.0, View::row_major(&a, m, k, false));
        let run = std::panic::catch_unwind(|| {
            let mut c = vec![0.0; m * n];
            let epi = Epilogue::default();
            gemm_prepacked(&pa, n, Rhs::Rows(&Lying), &mut c, n, false, epi, false);
        });
        let msg = run.expect_err("a step past the k block was accepted");
        let msg = (msg.downcast_ref::<&str>().copied())
            .or_else(|| msg.downcast_ref::<String>().map(String::as_str))
            .unwrap_or("");
        assert!(
            msg.contains("live_rows listed a step past its k block"),
            "{kernel:?}: {msg}"
        );
    }
}
