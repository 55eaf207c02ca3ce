//! The contracts between the driver and the microkernels: a register tile of C ([`Tile`]) and a broadcast
//! conv tile ([`BroadcastTile`]), the pointers and extents each kernel may read and write.

/// One microkernel call on the first h rows (h ≤ MR) of a tile: `c[i*ldc + j] (= or +=) Σ_p a[p*MR + i] ·
/// B_p[j]` for i < h, j < NR, then the epilogue if `bias` is non-null or `relu`. B's row p is `b + p*NR`
/// (packed), or, when `rows` is non-null (read in place, [`Shifted`]), its first NR/2 lanes are at
/// `b + rows[p]` and its last NR/2 at `b1 + rows[p]`.
///
/// With `ks` non-null, the tile sums only the `nks` k steps `ks[0] < ks[1] < … < kc` of its k block (the
/// other rows of B are zero in the tile's columns: the padding taps of a convolution), reading A's and B's
/// packed rows at those steps.
///
/// Contract: `a` points to `kc * MR` readable floats; `b` to `kc * NR` (packed), or `b + rows[p]` and
/// `b1 + rows[p]` each to NR/2 readable floats for every p < kc, `rows` to kc offsets; `c` to an `h x NR`
/// block with row stride `ldc` that is writable and not accessed by anyone else during the call; `bias` is
/// null or points to h readable floats.
pub(super) struct Tile {
    pub(super) kc: usize,
    pub(super) a: *const f32,
    pub(super) b: *const f32,
    pub(super) rows: *const usize,
    /// With `rows`: the base of the tile's second half (lanes L..2L of B's rows).
    pub(super) b1: *const f32,
    /// Null, or the `nks` k steps (increasing, each below kc) the tile sums.
    pub(super) ks: *const u32,
    pub(super) nks: usize,
    pub(super) c: *mut f32,
    pub(super) ldc: usize,
    pub(super) load: bool,
    pub(super) bias: *const f32,
    pub(super) relu: bool,
}

/// Tile rows (output positions) of the broadcast product ([`broadcast_conv`]).
pub(super) const BR: usize = 12;
/// Tile columns (output channels) of the broadcast product: two AVX-512 vectors.
pub(super) const BC: usize = 32;

/// One call of the broadcast kernel on the first h positions (h ≤ [`BR`]): for i < h, j < [`BC`],
/// `acc[i·BC + j] (= or += if load) Σ_p px[i][rows[p]] · w[p·BC + j]`.
///
/// Contract: `px[i] + rows[p]` is readable for i < h, p < kc; `w` points to kc·BC readable floats; `acc` to
/// BR·BC writable floats not accessed elsewhere during the call.
pub(super) struct BroadcastTile {
    pub(super) kc: usize,
    pub(super) px: [*const f32; BR],
    pub(super) rows: *const usize,
    pub(super) w: *const f32,
    pub(super) acc: *mut f32,
    pub(super) load: bool,
}

/// One register-tile kernel: H ≤ MR rows (a panel's last tile may have fewer) x two vectors of LANES
/// columns, `2·H` accumulators, one broadcast A element and two B vectors per FMA pair. Written once for
/// both instruction sets; `prefetch_next` adds one L2 prefetch of the next row panel's A per k step
/// (docs/architecture.md "The packed GEMM", the next A panel).
macro_rules! tile_kernel {
    ($(#[$doc:meta])* $name:ident, $feature:literal, $mr:literal, $lanes:literal, $zero:ident, $load:ident,
     $store:ident, $set1:ident, $fma:ident, $add:ident, $max:ident, $prefetch_next:literal) => {
        $(#[$doc])*
        ///
        /// # Safety
        /// The CPU supports the target features, and `t` satisfies [`Tile`]'s contract.
        #[target_feature(enable = $feature)]
        pub unsafe fn $name<const H: usize, const IND: bool, const SKIP: bool>(t: &Tile) {
            const MR: usize = $mr;
            const { assert!(H >= 1 && H <= MR) };
            const L: usize = $lanes;
            // SAFETY (whole body): every pointer offset stays inside the extents Tile's contract
            // guarantees: a + q·MR + i < kc·MR (i < H ≤ MR; q is p < kc, or ks[p] < kc for p < nks),
            // b + q·2L + 2L ≤ kc·2L (packed) or
            // b + rows[p] + L and b1 + rows[p] + L readable (IND, rows + p < kc), c + i·ldc + 2L ≤ the tile's H rows,
            // bias + i < H.
            unsafe {
                let mut c0 = [$zero(); H];
                let mut c1 = [$zero(); H];
                // C is read only after the k loop (C + Σ), so its rows, usually far apart in memory, are
                // fetched while the loop runs instead of stalling its start
                if t.load {
                    for i in 0..H {
                        _mm_prefetch::<_MM_HINT_T0>(t.c.add(i * t.ldc) as *const i8);
                        _mm_prefetch::<_MM_HINT_T0>(t.c.add(i * t.ldc + L) as *const i8);
                    }
                }
                // the next row panel's A (the next tile's, kc·MR floats on in the packed A), one line per
                // step into L2: the first pass over a k block's A panels then does not wait on memory.
                // Prefetches never fault, so the address past the last panel is harmless (wrapping_add:
                // it is never dereferenced)
                let next = t.a.wrapping_add(t.kc * MR);
                let steps = if SKIP { t.nks } else { t.kc };
                for p in 0..steps {
                    // the packed row this step reads: p, or the p-th listed step when skipping
                    let q = if SKIP { *t.ks.add(p) as usize } else { p };
                    if $prefetch_next {
                        _mm_prefetch::<_MM_HINT_T1>(next.wrapping_add(q * MR) as *const i8);
                    }
                    let (b0, b1) = if IND {
                        let r = *t.rows.add(p);
                        ($load(t.b.add(r)), $load(t.b1.add(r)))
                    } else {
                        let b = t.b.add(q * 2 * L);
                        ($load(b), $load(b.add(L)))
                    };
                    let a = t.a.add(q * MR);
                    for i in 0..H {
                        let av = $set1(*a.add(i));
                        c0[i] = $fma(av, b0, c0[i]);
                        c1[i] = $fma(av, b1, c1[i]);
                    }
                }
                if t.load {
                    for i in 0..H {
                        c0[i] = $add($load(t.c.add(i * t.ldc)), c0[i]);
                        c1[i] = $add($load(t.c.add(i * t.ldc + L)), c1[i]);
                    }
                }
                if !t.bias.is_null() {
                    for i in 0..H {
                        let bv = $set1(*t.bias.add(i));
                        c0[i] = $add(c0[i], bv);
                        c1[i] = $add(c1[i], bv);
                    }
                }
                if t.relu {
                    let z = $zero();
                    for i in 0..H {
                        c0[i] = $max(c0[i], z);
                        c1[i] = $max(c1[i], z);
                    }
                }
                for i in 0..H {
                    $store(t.c.add(i * t.ldc), c0[i]);
                    $store(t.c.add(i * t.ldc + L), c1[i]);
                }
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
pub(super) use tile_kernel;
