//! The AVX-512 microkernels: the 12 x 32 register tile of the packed GEMM, the A-panel packing by 16 x 16
//! register transposes, and the broadcast conv's H x 32 tile (chosen when the CPU has AVX-512F, `kernel`).
//! Every function is `unsafe` with the contract of its `# Safety` section; the microkernel contracts are in
//! `microkernel`.

use std::arch::x86_64::*;

use super::microkernel::{BroadcastTile, Tile, tile_kernel};

tile_kernel!(
    /// 12 x 32 tile on AVX-512: 24 zmm accumulators.
    tile_avx512, "avx512f", 12, 16, _mm512_setzero_ps, _mm512_loadu_ps, _mm512_storeu_ps,
    _mm512_set1_ps, _mm512_fmadd_ps, _mm512_add_ps, _mm512_max_ps, true
);

/// Writes the transpose of a 16 x 16 block: source row j is the 16 floats at `src + j·ld_src`, and
/// destination row q (the source's column q) goes to the 16 floats at `dst + q·ld_dst`.
///
/// # Safety
/// The CPU supports AVX-512F; `src + j·ld_src .. + 16` is readable and `dst + q·ld_dst .. + 16` writable for
/// j, q < 16, and the two do not overlap.
#[target_feature(enable = "avx512f")]
pub unsafe fn transpose16(src: *const f32, ld_src: usize, dst: *mut f32, ld_dst: usize) {
    let rows = std::array::from_fn(|j| src.wrapping_add(j * ld_src));
    // SAFETY: forwarded from this function's contract (row j is src + j·ld_src).
    unsafe { transpose16_rows(&rows, dst, ld_dst) }
}

/// [`transpose16`] with the 16 source rows anywhere: row j is the 16 floats at `src[j]`.
///
/// # Safety
/// The CPU supports AVX-512F; `src[j] .. + 16` is readable and `dst + q·ld_dst .. + 16` writable for j,
/// q < 16, and the two do not overlap.
#[target_feature(enable = "avx512f")]
pub unsafe fn transpose16_rows(src: &[*const f32; 16], dst: *mut f32, ld_dst: usize) {
    // SAFETY (whole body): every load and store is one of the 16-float rows the contract names.
    unsafe {
        let mut r = [_mm512_setzero_ps(); 16];
        for (r, &s) in r.iter_mut().zip(src) {
            *r = _mm512_loadu_ps(s);
        }
        for (q, v) in transposed16(r).into_iter().enumerate() {
            _mm512_storeu_ps(dst.add(q * ld_dst), v);
        }
    }
}

/// Packs `blocks` x 16 columns of 12 rows of A into a 12-row A panel (column p's 12 entries at `dst + 12·p`),
/// each scaled by `alpha`: per 16 columns, 12 row loads, a register transpose (four zero rows below) and 16
/// stores of 12 lanes. Row i's columns are the floats at `rows[i]`, `rows[i] + 1`, ...
///
/// # Safety
/// The CPU supports AVX-512F; `rows[i] .. + 16·blocks` is readable for i < 12 and `dst .. + 12·16·blocks`
/// writable, not overlapping any row.
#[target_feature(enable = "avx512f")]
pub unsafe fn pack_a12(rows: &[*const f32; 12], blocks: usize, alpha: f32, dst: *mut f32) {
    let a = _mm512_set1_ps(alpha);
    // SAFETY (whole body): block t reads columns 16t..16t + 16 of each row and writes floats
    // 192t..192t + 192 of dst (the last store's 16 lanes end at 192t + 15·12 + 16 ≤ 192t + 196, but only
    // its first 12 are written: the mask), inside the extents the contract names.
    unsafe {
        for t in 0..blocks {
            let mut r = [_mm512_setzero_ps(); 16];
            for (i, row) in rows.iter().enumerate() {
                r[i] = _mm512_mul_ps(a, _mm512_loadu_ps(row.add(16 * t)));
            }
            for (q, v) in transposed16(r).into_iter().enumerate() {
                _mm512_mask_storeu_ps(dst.add(192 * t + 12 * q), 0x0fff, v);
            }
        }
    }
}

/// The transpose of 16 rows of 16 floats held in registers (row q of the result is column q of `r`), by
/// three shuffle stages (32-bit, 64-bit and 128-bit interleaves).
#[target_feature(enable = "avx512f")]
#[inline]
fn transposed16(r: [__m512; 16]) -> [__m512; 16] {
    // per 128-bit lane: t[2i] = (a0 b0 a1 b1), t[2i + 1] = (a2 b2 a3 b3) of rows a = 2i, b = 2i + 1
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // u[4g + c], lane l: rows 4g..4g + 4 at column 4l + c
    let mut u = [_mm512_setzero_ps(); 16];
    let lo = |a: __m512, b: __m512| {
        _mm512_castpd_ps(_mm512_unpacklo_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
    };
    let hi = |a: __m512, b: __m512| {
        _mm512_castpd_ps(_mm512_unpackhi_pd(_mm512_castps_pd(a), _mm512_castps_pd(b)))
    };
    for g in 0..4 {
        let (t0, t1, t2, t3) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        u[4 * g] = lo(t0, t2);
        u[4 * g + 1] = hi(t0, t2);
        u[4 * g + 2] = lo(t1, t3);
        u[4 * g + 3] = hi(t1, t3);
    }
    // 0x88 takes 128-bit lanes (a0, a2, b0, b2), 0xdd takes (a1, a3, b1, b3)
    let mut out = [_mm512_setzero_ps(); 16];
    for c in 0..4 {
        let v0 = _mm512_shuffle_f32x4::<0x88>(u[c], u[4 + c]);
        let v1 = _mm512_shuffle_f32x4::<0xdd>(u[c], u[4 + c]);
        let w0 = _mm512_shuffle_f32x4::<0x88>(u[8 + c], u[12 + c]);
        let w1 = _mm512_shuffle_f32x4::<0xdd>(u[8 + c], u[12 + c]);
        out[c] = _mm512_shuffle_f32x4::<0x88>(v0, w0);
        out[c + 8] = _mm512_shuffle_f32x4::<0xdd>(v0, w0);
        out[c + 4] = _mm512_shuffle_f32x4::<0x88>(v1, w1);
        out[c + 12] = _mm512_shuffle_f32x4::<0xdd>(v1, w1);
    }
    out
}

/// The broadcast conv kernel ([`super::broadcast_conv`]): H positions x 32 channels, 2·H zmm accumulators;
/// per k step one broadcast per position (each from its own place in x) and two weight vectors.
///
/// # Safety
/// The CPU supports AVX-512F, and `t` satisfies [`BroadcastTile`]'s contract for H rows.
#[target_feature(enable = "avx512f")]
pub unsafe fn broadcast_avx512<const H: usize>(t: &BroadcastTile) {
    const { assert!(H >= 1 && H <= 12) };
    // SAFETY (whole body): px[i] + rows[p] (i < H, p < kc) and w + 32p .. + 32 are readable, acc + 32i .. +
    // 32 (i < H ≤ 12) writable: the contract.
    unsafe {
        let mut c0 = [_mm512_setzero_ps(); H];
        let mut c1 = [_mm512_setzero_ps(); H];
        let px: [*const f32; H] = std::array::from_fn(|i| t.px[i]);
        for p in 0..t.kc {
            let r = *t.rows.add(p);
            let w = t.w.add(p * 32);
            let (b0, b1) = (_mm512_loadu_ps(w), _mm512_loadu_ps(w.add(16)));
            for i in 0..H {
                // one asm block per position: the broadcast and its two FMAs stay together (left to
                // itself the compiler hoists all H broadcasts and spills accumulators to make room)
                std::arch::asm!(
                    "vbroadcastss {a}, dword ptr [{p} + 4*{r}]",
                    "vfmadd231ps {c0}, {a}, {b0}",
                    "vfmadd231ps {c1}, {a}, {b1}",
                    a = out(zmm_reg) _,
                    p = in(reg) px[i],
                    r = in(reg) r,
                    b0 = in(zmm_reg) b0,
                    b1 = in(zmm_reg) b1,
                    c0 = inout(zmm_reg) c0[i],
                    c1 = inout(zmm_reg) c1[i],
                    options(readonly, nostack, preserves_flags),
                );
            }
        }
        for i in 0..H {
            let d = t.acc.add(32 * i);
            if t.load {
                c0[i] = _mm512_add_ps(_mm512_loadu_ps(d), c0[i]);
                c1[i] = _mm512_add_ps(_mm512_loadu_ps(d.add(16)), c1[i]);
            }
            _mm512_storeu_ps(d, c0[i]);
            _mm512_storeu_ps(d.add(16), c1[i]);
        }
    }
}

/// Stores a broadcast tile (`acc`: h rows of 32 channels) into its channels' rows of y, transposed: channel j
/// < nch gets `relu?(acc[i][j] + bias[j])` (bias if `add_bias`) at `y + j·ldy + i` for i < h.
///
/// # Safety
/// The CPU supports AVX-512F; `acc` has 12·32 readable floats, `bias` 32, and `y + j·ldy .. + h` is writable
/// for j < nch ≤ 32 and h ≤ 12.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn store_broadcast_tile(
    acc: *const f32,
    h: usize,
    bias: *const f32,
    add_bias: bool,
    relu: bool,
    y: *mut f32,
    ldy: usize,
    nch: usize,
) {
    let mask: __mmask16 = ((1u32 << h) - 1) as __mmask16;
    // SAFETY (whole body): reads acc rows i < 12 and bias + 16·half .. + 16, writes h lanes of rows j < nch.
    unsafe {
        for half in 0..2 {
            if 16 * half >= nch {
                break;
            }
            let bv = _mm512_loadu_ps(bias.add(16 * half));
            let mut r = [_mm512_setzero_ps(); 16];
            for (i, v) in r.iter_mut().enumerate().take(h) {
                let mut x = _mm512_loadu_ps(acc.add(32 * i + 16 * half));
                if add_bias {
                    x = _mm512_add_ps(x, bv);
                }
                if relu {
                    x = _mm512_max_ps(x, _mm512_setzero_ps());
                }
                *v = x;
            }
            for (q, v) in transposed16(r)
                .into_iter()
                .enumerate()
                .take(nch - 16 * half)
            {
                _mm512_mask_storeu_ps(y.add((16 * half + q) * ldy), mask, v);
            }
        }
    }
}
