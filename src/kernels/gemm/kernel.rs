//! Which microkernel runs (AVX-512 12x32 or AVX2 6x16, detected at run time unless `GO_N3RDET_GEMM` in
//! `kernels::tuning` narrows it), its tile sizes, and the dispatch of one tile to its instantiation.

use super::microkernel::Tile;
use std::sync::OnceLock;

/// Depth of one k block: a packed B panel (`KC x NR`) and an A panel (`KC x MR`) fit L1 together.
pub const KC: usize = 256;

/// The microkernel in use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// 12 x 32 tile, 24 zmm accumulators.
    Avx512,
    /// 6 x 16 tile, 12 ymm accumulators.
    Avx2,
}

impl Kernel {
    /// The best kernel this CPU runs, or None (then GEMM falls back to faer). `GO_N3RDET_GEMM=faer|avx2|avx512`
    /// overrides the choice (an unsupported request falls back to the detected one).
    pub fn detected() -> Option<Kernel> {
        static CHOICE: OnceLock<Option<Kernel>> = OnceLock::new();
        *CHOICE.get_or_init(|| {
            let best = Self::supported().into_iter().next();
            match crate::kernels::tuning::gemm_request() {
                Some("faer") => None,
                Some("avx2") if Self::Avx2.is_supported() => Some(Self::Avx2),
                _ => best,
            }
        })
    }

    /// Kernels this CPU can run, best first.
    pub fn supported() -> Vec<Kernel> {
        [Kernel::Avx512, Kernel::Avx2]
            .into_iter()
            .filter(|k| k.is_supported())
            .collect()
    }

    pub(super) fn is_supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Kernel::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
                Kernel::Avx2 => {
                    std::arch::is_x86_feature_detected!("avx2")
                        && std::arch::is_x86_feature_detected!("fma")
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = self;
            false
        }
    }

    /// Tile rows.
    pub fn mr(self) -> usize {
        match self {
            Kernel::Avx512 => 12,
            Kernel::Avx2 => 6,
        }
    }

    /// Tile columns.
    pub fn nr(self) -> usize {
        match self {
            Kernel::Avx512 => 32,
            Kernel::Avx2 => 16,
        }
    }

    /// A short name for `go-n3rdet info`.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "AVX-512 12x32",
            Kernel::Avx2 => "AVX2+FMA 6x16",
        }
    }

    /// Runs the microkernel on the first `h` rows (1..=MR) of one tile; `IND`: B's rows are read in place
    /// through `t.rows`; `SKIP`: only the k steps listed in `t.ks` are summed (see [`Tile`]).
    ///
    /// # Safety
    /// `t` must satisfy the contract documented on [`Tile`] for `h` rows (with `t.rows` non-null iff `IND`, `t.ks`
    /// non-null iff `SKIP`, not both),
    /// and the CPU must support `self`.
    pub(super) unsafe fn run<const IND: bool, const SKIP: bool>(self, t: &Tile, h: usize) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: forwarded from this function's contract.
        unsafe {
            use super::avx2::tile_avx2 as t2;
            use super::avx512::tile_avx512 as t5;
            match (self, h) {
                (Kernel::Avx512, 12) => t5::<12, IND, SKIP>(t),
                (Kernel::Avx512, 11) => t5::<11, IND, SKIP>(t),
                (Kernel::Avx512, 10) => t5::<10, IND, SKIP>(t),
                (Kernel::Avx512, 9) => t5::<9, IND, SKIP>(t),
                (Kernel::Avx512, 8) => t5::<8, IND, SKIP>(t),
                (Kernel::Avx512, 7) => t5::<7, IND, SKIP>(t),
                (Kernel::Avx512, 6) => t5::<6, IND, SKIP>(t),
                (Kernel::Avx512, 5) => t5::<5, IND, SKIP>(t),
                (Kernel::Avx512, 4) => t5::<4, IND, SKIP>(t),
                (Kernel::Avx512, 3) => t5::<3, IND, SKIP>(t),
                (Kernel::Avx512, 2) => t5::<2, IND, SKIP>(t),
                (Kernel::Avx512, 1) => t5::<1, IND, SKIP>(t),
                (Kernel::Avx2, 6) => t2::<6, IND, SKIP>(t),
                (Kernel::Avx2, 5) => t2::<5, IND, SKIP>(t),
                (Kernel::Avx2, 4) => t2::<4, IND, SKIP>(t),
                (Kernel::Avx2, 3) => t2::<3, IND, SKIP>(t),
                (Kernel::Avx2, 2) => t2::<2, IND, SKIP>(t),
                (Kernel::Avx2, 1) => t2::<1, IND, SKIP>(t),
                _ => unreachable!("tile height {h} out of range for {self:?}"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (t, h);
            unreachable!("no packed kernel on this architecture")
        }
    }
}

/// [`Kernel::run`] with B packed, read in place when `t.rows` is non-null, or at the k steps `t.ks` when that is
/// non-null.
///
/// # Safety
/// As [`Kernel::run`].
pub(super) unsafe fn run_tile(kernel: Kernel, t: &Tile, h: usize) {
    // SAFETY: forwarded.
    unsafe {
        match (t.rows.is_null(), t.ks.is_null()) {
            (true, true) => kernel.run::<false, false>(t, h),
            (true, false) => kernel.run::<false, true>(t, h),
            _ => kernel.run::<true, false>(t, h),
        }
    }
}
