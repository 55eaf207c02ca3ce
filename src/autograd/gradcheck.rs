//! Finite-difference gradient checks (central differences in f64).

use crate::autograd::no_grad;
use crate::tensor::{SeededRng, Tensor};

/// Tolerances and step of a gradient check.
#[derive(Clone, Copy, Debug)]
pub struct GradcheckOpts {
    /// Finite-difference step.
    pub eps: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Relative tolerance (against the larger of the two magnitudes).
    pub rtol: f64,
    /// Seed of the random output projection.
    pub seed: u64,
    /// Check at most this many elements per input (evenly spread), to bound the cost on large inputs.
    pub max_elems: usize,
    /// For piecewise-smooth functions (discrete view selection, validity masks): each element is also
    /// differenced with step eps/2, and where the two estimates disagree the function has a jump or kink within
    /// eps of the point, so the element is skipped; so is an element whose estimate with step eps/10 agrees with
    /// the analytic value (a kink within eps/2 spoils the eps and eps/2 estimates alike); at most this many may
    /// be skipped in total (0: plain check).
    pub max_discontinuities: usize,
}

impl Default for GradcheckOpts {
    fn default() -> Self {
        Self {
            eps: 1e-6,
            atol: 1e-6,
            rtol: 1e-5,
            seed: 7,
            max_elems: 400,
            max_discontinuities: 0,
        }
    }
}

/// The first mismatch found by [`gradcheck`].
#[derive(Debug)]
pub struct GradMismatch {
    /// Which input.
    pub input: usize,
    /// Flat element index.
    pub element: usize,
    /// Gradient from backward.
    pub analytic: f64,
    /// Gradient from central differences.
    pub numeric: f64,
}

impl std::fmt::Display for GradMismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "input {} element {}: analytic {:.9e} vs numeric {:.9e}",
            self.input, self.element, self.analytic, self.numeric
        )
    }
}

/// Checks the backward rules of `f` at `inputs` against central differences.
///
/// The output is reduced to a scalar with fixed random weights, L = Σ w ⊙ f(x), so every output element's
/// gradient is exercised. Each checked input element is perturbed by ±eps; the numeric derivative
/// (L(x+eps) - L(x-eps)) / 2eps must match the analytic one within `atol + rtol * max(|a|, |n|)`. Returns the
/// number of elements skipped as discontinuities (see [`GradcheckOpts::max_discontinuities`]).
pub fn gradcheck(
    f: impl Fn(&[Tensor<f64>]) -> Tensor<f64>,
    inputs: &[Tensor<f64>],
    opts: GradcheckOpts,
) -> Result<usize, GradMismatch> {
    let leaves: Vec<Tensor<f64>> = inputs.iter().map(|t| t.detach().with_grad()).collect();
    let out = f(&leaves);
    let mut rng = SeededRng::new(opts.seed);
    let w = Tensor::<f64>::rand_uniform(out.shape(), 0.5, 1.5, &mut rng);
    let loss = out.mul(&w).sum_all();
    loss.backward();
    let analytic: Vec<Vec<f64>> = leaves
        .iter()
        .map(|l| {
            l.grad()
                .map(|g| g.to_vec())
                .unwrap_or_else(|| vec![0.0; l.numel()])
        })
        .collect();
    let eval = |xs: &[Tensor<f64>]| no_grad(|| f(xs).mul(&w).sum_all().item());
    let central = |ii: usize, e: usize, eps: f64| {
        let inp = &inputs[ii];
        let mut plus: Vec<Tensor<f64>> = inputs.iter().map(|t| t.detach()).collect();
        let mut minus = plus.clone();
        let mut dp = inp.to_vec();
        dp[e] += eps;
        plus[ii] = Tensor::from_vec(dp, inp.shape());
        let mut dm = inp.to_vec();
        dm[e] -= eps;
        minus[ii] = Tensor::from_vec(dm, inp.shape());
        (eval(&plus) - eval(&minus)) / (2.0 * eps)
    };
    let mut skipped = 0;
    for (ii, inp) in inputs.iter().enumerate() {
        let n = inp.numel();
        let step = n.div_ceil(opts.max_elems.max(1)).max(1);
        for e in (0..n).step_by(step) {
            let numeric = central(ii, e, opts.eps);
            let a = analytic[ii][e];
            let tol = opts.atol + opts.rtol * a.abs().max(numeric.abs());
            if opts.max_discontinuities > 0 && (a - numeric).abs() > tol {
                let half = central(ii, e, opts.eps / 2.0);
                if (half - numeric).abs() > tol && skipped < opts.max_discontinuities {
                    skipped += 1;
                    continue;
                }
                // a kink closer than eps/2 spoils both steps alike; a step of eps/10 that steps past it no
                // longer does: if that estimate agrees, the mismatch came from the kink (a smooth function with
                // a wrong gradient disagrees at every step)
                let fine = central(ii, e, opts.eps / 10.0);
                let fine_tol = opts.atol + opts.rtol * a.abs().max(fine.abs());
                if (a - fine).abs() <= fine_tol && skipped < opts.max_discontinuities {
                    skipped += 1;
                    continue;
                }
            }
            if (a - numeric).abs() > tol || a.is_nan() != numeric.is_nan() {
                return Err(GradMismatch {
                    input: ii,
                    element: e,
                    analytic: a,
                    numeric,
                });
            }
        }
    }
    Ok(skipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catches_a_wrong_backward_rule() {
        let x = Tensor::<f64>::from_f64s(&[0.3, -1.2, 2.0], &[3]);
        // right rule passes
        assert!(
            gradcheck(
                |t| t[0].unary_op(
                    "sq",
                    |v| v * v,
                    |v, _| 2.0 * v,
                    crate::ops::elementwise::Reads::INPUT
                ),
                std::slice::from_ref(&x),
                GradcheckOpts::default()
            )
            .is_ok()
        );
        // a rule off by a factor is reported with the element
        let e = gradcheck(
            |t| {
                t[0].unary_op(
                    "sq_bad",
                    |v| v * v,
                    |v, _| 2.1 * v,
                    crate::ops::elementwise::Reads::INPUT,
                )
            },
            &[x],
            GradcheckOpts::default(),
        );
        let e = e.expect_err("wrong rule must fail");
        assert_eq!(e.input, 0);
        assert!((e.analytic - e.numeric).abs() > 1e-3);
    }
}
