//! The instruction set that elementwise loops and per-channel passes are compiled for, chosen at run time
//! (docs/architecture.md "Wide elementwise loops").
//!
//! The crate is built for the baseline x86-64 target, where the compiler may vectorise only with SSE2 (two
//! f64 or four f32 lanes). [`Isa::run`] calls a closure from a function compiled with AVX2 + FMA or AVX-512
//! enabled; the closure is inlined into it, so the loops inside are vectorised for the wider registers.
//! The operations stay the same: IEEE adds, multiplies, conversions, square roots and comparisons round the
//! same way at any vector width, the compiler never fuses a multiply and an add (or reorders a float sum)
//! on its own, and an explicit `mul_add` is exactly rounded with or without FMA instructions. So a loop gives
//! the same bits under every [`Isa`], which `tests/it/kernel_reference.rs` (`wide_loops_give_the_baseline_bits`)
//! checks.

use std::cell::Cell;
use std::sync::OnceLock;

/// An instruction set a loop can be compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512 (F, BW, DQ, VL) with AVX2 and FMA.
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// What the crate is built for (SSE2 on x86-64).
    Baseline,
}

thread_local! {
    static OVERRIDE: Cell<Option<Isa>> = const { Cell::new(None) };
}

/// Makes [`Isa::current`] on this thread return `isa` (if this CPU runs it; else the detected one), or the
/// detected one for `None`. Tests use it to compare the instruction sets' bits.
pub fn set_thread_isa(isa: Option<Isa>) {
    OVERRIDE.with(|o| o.set(isa));
}

impl Isa {
    /// The widest instruction set this CPU runs. `GO_N3RDET_SIMD=baseline|avx2` narrows it (to compare).
    pub fn detected() -> Isa {
        static CHOICE: OnceLock<Isa> = OnceLock::new();
        *CHOICE.get_or_init(|| {
            let best = [Isa::Avx512, Isa::Avx2]
                .into_iter()
                .find(|i| i.is_supported())
                .unwrap_or(Isa::Baseline);
            match crate::kernels::tuning::simd_request() {
                Some("baseline") => Isa::Baseline,
                Some("avx2") if Isa::Avx2.is_supported() => Isa::Avx2,
                _ => best,
            }
        })
    }

    /// The set for loops started from this thread: [`set_thread_isa`]'s, else [`Isa::detected`]. Read it
    /// before a parallel loop and pass it into the loop's closures (worker threads have their own overrides).
    pub fn current() -> Isa {
        match OVERRIDE.with(|o| o.get()) {
            Some(isa) if isa.is_supported() => isa,
            _ => Isa::detected(),
        }
    }

    /// Its name, as `go-n3rdet info` prints it.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2+fma",
            Isa::Baseline => "baseline",
        }
    }

    /// Whether this CPU runs it.
    pub fn is_supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Isa::Avx512 => {
                    has!("avx512f")
                        && has!("avx512bw")
                        && has!("avx512dq")
                        && has!("avx512vl")
                        && Isa::Avx2.is_supported()
                }
                Isa::Avx2 => has!("avx2") && has!("fma"),
                Isa::Baseline => true,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Isa::Baseline
        }
    }

    /// `f()`, compiled with this instruction set enabled when the CPU runs it (else as built).
    #[inline(always)]
    pub fn run<R>(self, f: impl FnOnce() -> R) -> R {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: each function only enables target features, which is sound exactly when the CPU has
            // them, and is_supported checked that it does (the check is cached by the standard library).
            match self {
                Isa::Avx512 if self.is_supported() => return unsafe { with_avx512(f) },
                Isa::Avx2 if self.is_supported() => return unsafe { with_avx2(f) },
                _ => {}
            }
        }
        f()
    }
}

/// `f()` inlined into a function compiled for AVX-512.
///
/// # Safety
/// The CPU supports AVX-512 F, BW, DQ and VL, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// `f()` inlined into a function compiled for AVX2 + FMA.
///
/// # Safety
/// The CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}
