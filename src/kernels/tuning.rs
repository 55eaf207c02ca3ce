//! The switchboard: every environment knob of the kernels and every per-shape rule that picks a kernel path,
//! read and documented here once (docs/architecture.md, "Tuning"). The kernels ask this module; nothing else
//! reads the environment. `go-n3rdet info` prints [`report`], the value of each in force, and every program
//! of ours calls [`check_environment`] first, so a misspelt value is refused with an error instead of being
//! ignored. The SIMD, direct and broadcast knobs and the choice between our two GEMM microkernels pick among
//! paths with the same bits (tests/it/kernel_reference.rs and tests/it/packed_gemm.rs compare them);
//! `GO_N3RDET_GEMM=faer` runs faer's GEMM, whose sums round differently. How the rules were measured is in docs/performance-log.md.

use std::sync::OnceLock;

/// One environment knob: its variable, the values it takes, and what it does.
#[derive(Clone, Copy, Debug)]
pub struct Knob {
    /// The environment variable.
    pub var: &'static str,
    /// Its allowed values, `|`-separated.
    pub values: &'static str,
    /// What it does.
    pub about: &'static str,
}

/// `GO_N3RDET_GEMM`: the f32 GEMM kernel.
pub const GEMM: Knob = Knob {
    var: "GO_N3RDET_GEMM",
    values: "faer|avx2|avx512",
    about: "f32 GEMM kernel: faer, or our packed AVX2 / AVX-512 microkernel (a kernel this CPU lacks falls back \
            to the detected one); unset: the widest this CPU runs",
};
/// `GO_N3RDET_SIMD`: the instruction set of the elementwise loops and BN's passes.
pub const SIMD: Knob = Knob {
    var: "GO_N3RDET_SIMD",
    values: "baseline|avx2|avx512",
    about: "instruction set of the elementwise loops and BN's passes (narrowing only); unset: the widest",
};
/// `GO_N3RDET_DIRECT_CONV`: direct convolutions everywhere or nowhere.
pub const DIRECT_CONV: Knob = Knob {
    var: "GO_N3RDET_DIRECT_CONV",
    values: "on|off",
    about: "the forward and same-size dX of every conv that can run direct (not pointwise, windows \
            overlapping) do (on) or none does (off); unset: the per-shape rule below",
};
/// `GO_N3RDET_BROADCAST_CONV`: broadcast convolutions everywhere or nowhere.
pub const BROADCAST_CONV: Knob = Knob {
    var: "GO_N3RDET_BROADCAST_CONV",
    values: "on|off",
    about: "every pass of every conv that can run as a broadcast product (AVX-512) does (on) or none does \
            (off); unset: the per-shape rule below",
};
/// `GO_N3RDET_OP_PROFILE`: the benches print their wall time per op.
pub const OP_PROFILE: Knob = Knob {
    var: "GO_N3RDET_OP_PROFILE",
    values: "1",
    about: "benches/detector.rs prints the wall time per op of its steps first (autograd::profile)",
};

/// Every knob, in the order `info` prints them.
pub const KNOBS: [Knob; 5] = [GEMM, SIMD, DIRECT_CONV, BROADCAST_CONV, OP_PROFILE];

/// The im2col workspace of one conv chunk, bytes: chunks of output columns are cut so that K x columns stays
/// below it, small enough to stay in the allocator's cache of recycled blocks (first-touch faults on 64 MB
/// tiles cost as much as the im2col itself).
pub const IM2COL_BUDGET_BYTES: usize = 16 << 20;
/// Output positions per item below which a conv keeps implicit im2col instead of running direct: one product
/// per item would be too small to spread over the threads.
pub const DIRECT_MIN_POSITIONS: usize = 1024;
/// Columns a direct 3D conv at stride 1 may compute and drop, as a share of its outputs, and still run direct
/// (enough for the neck's largest level, not for its 20x20x8 level).
pub const DIRECT_MAX_EXTRA: f64 = 0.08;
/// Output channels up to which every conv's forward runs as a broadcast product on AVX-512 (the inputs are
/// re-read once per panel of 32 channels, so wider convs read them from L3).
pub const BROADCAST_MAX_CHANNELS: usize = 128;
/// Weights (bytes) up to which a wider conv at stride 1 or in 3D also runs as a broadcast product, when it has
/// at most [`BROADCAST_MAX_WIDE_POSITIONS`] output positions over all items.
pub const BROADCAST_MAX_WIDE_WEIGHTS: usize = 8 << 20;
/// See [`BROADCAST_MAX_WIDE_WEIGHTS`].
pub const BROADCAST_MAX_WIDE_POSITIONS: usize = 4096;
/// Output positions per item from which a pointwise conv is one product per item (smaller items are put side
/// by side in one product).
pub const POINTWISE_PER_ITEM: usize = 512;
/// Operands at least this large (m·k) are packed into GEMM panels in parallel.
pub const PARALLEL_PACK: usize = 1 << 18;
/// Columns of C one GEMM task covers per B block (a multiple of both kernels' NR).
pub const NC: usize = 480;

/// The per-shape rules, (name, value) as `info` prints them.
pub fn rules() -> Vec<(&'static str, String)> {
    vec![
        ("IM2COL_BUDGET_BYTES", IM2COL_BUDGET_BYTES.to_string()),
        ("DIRECT_MIN_POSITIONS", DIRECT_MIN_POSITIONS.to_string()),
        ("DIRECT_MAX_EXTRA", DIRECT_MAX_EXTRA.to_string()),
        ("BROADCAST_MAX_CHANNELS", BROADCAST_MAX_CHANNELS.to_string()),
        (
            "BROADCAST_MAX_WIDE_WEIGHTS",
            BROADCAST_MAX_WIDE_WEIGHTS.to_string(),
        ),
        (
            "BROADCAST_MAX_WIDE_POSITIONS",
            BROADCAST_MAX_WIDE_POSITIONS.to_string(),
        ),
        ("POINTWISE_PER_ITEM", POINTWISE_PER_ITEM.to_string()),
        ("PARALLEL_PACK", PARALLEL_PACK.to_string()),
        ("NC", NC.to_string()),
    ]
}

/// The value of `knob` in the environment: `Ok(None)` when unset, an error naming the variable and its values
/// when set to anything else.
pub fn parse(knob: &Knob, value: Option<&str>) -> Result<Option<&'static str>, String> {
    let Some(v) = value else { return Ok(None) };
    knob.values
        .split('|')
        .find(|a| *a == v)
        .map(Some)
        .ok_or_else(|| {
            format!(
                "environment variable {}={v:?} is not one of {} ({})",
                knob.var, knob.values, knob.about
            )
        })
}

/// `knob`'s value, read once per process; an invalid value reads as unset here ([`check_environment`]
/// refuses it before any work starts).
fn read(
    knob: &'static Knob,
    cell: &'static OnceLock<Option<&'static str>>,
) -> Option<&'static str> {
    *cell.get_or_init(|| {
        let v = std::env::var(knob.var).ok();
        parse(knob, v.as_deref()).ok().flatten()
    })
}

/// `GO_N3RDET_GEMM` as set: `Some("faer" | "avx2" | "avx512")` or `None`.
pub fn gemm_request() -> Option<&'static str> {
    static C: OnceLock<Option<&'static str>> = OnceLock::new();
    read(&GEMM, &C)
}

/// `GO_N3RDET_SIMD` as set: `Some("baseline" | "avx2" | "avx512")` or `None`.
pub fn simd_request() -> Option<&'static str> {
    static C: OnceLock<Option<&'static str>> = OnceLock::new();
    read(&SIMD, &C)
}

/// `GO_N3RDET_DIRECT_CONV` as set: `Some(true)` for on, `Some(false)` for off, `None` for the rule.
pub fn direct_conv_request() -> Option<bool> {
    static C: OnceLock<Option<&'static str>> = OnceLock::new();
    read(&DIRECT_CONV, &C).map(|v| v == "on")
}

/// `GO_N3RDET_BROADCAST_CONV` as set: `Some(true)` for on, `Some(false)` for off, `None` for the rule.
pub fn broadcast_conv_request() -> Option<bool> {
    static C: OnceLock<Option<&'static str>> = OnceLock::new();
    read(&BROADCAST_CONV, &C).map(|v| v == "on")
}

/// Whether `GO_N3RDET_OP_PROFILE` is set (to 1).
pub fn op_profile_requested() -> bool {
    static C: OnceLock<Option<&'static str>> = OnceLock::new();
    read(&OP_PROFILE, &C).is_some()
}

/// Checks every knob that is set: an error naming each one whose value is not allowed.
pub fn check_environment() -> Result<(), String> {
    let bad: Vec<String> = KNOBS
        .iter()
        .filter_map(|k| parse(k, std::env::var(k.var).ok().as_deref()).err())
        .collect();
    if bad.is_empty() {
        Ok(())
    } else {
        Err(bad.join("\n"))
    }
}

/// Every knob with its value in the environment (`unset` when not set), for `go-n3rdet info`.
pub fn report() -> Vec<(Knob, String)> {
    KNOBS
        .iter()
        .map(|k| (*k, std::env::var(k.var).unwrap_or_else(|_| "unset".into())))
        .collect()
}
