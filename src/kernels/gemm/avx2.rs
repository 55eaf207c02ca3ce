//! The AVX2 + FMA microkernels: the 6 x 16 register tile of the packed GEMM and the A-panel packing by 8 x 8
//! register transposes (chosen on CPUs with AVX2 and FMA but no AVX-512, or with `GO_N3RDET_GEMM=avx2`).
//! Every function is `unsafe` with the contract of its `# Safety` section.

use std::arch::x86_64::*;

use super::microkernel::{Tile, tile_kernel};

tile_kernel!(
    /// 6 x 16 tile on AVX2 + FMA: 12 ymm accumulators.
    tile_avx2, "avx2,fma", 6, 8, _mm256_setzero_ps, _mm256_loadu_ps, _mm256_storeu_ps,
    _mm256_set1_ps, _mm256_fmadd_ps, _mm256_add_ps, _mm256_max_ps, false
);

/// Writes the transpose of an 8 x 8 block: source row j is the 8 floats at `src + j·ld_src`, and destination
/// row q (the source's column q) goes to the 8 floats at `dst + q·ld_dst`. Three shuffle stages (32-bit and
/// 64-bit interleaves within 128-bit lanes, then the lanes) instead of 64 scalar stores.
///
/// # Safety
/// The CPU supports AVX; `src + j·ld_src .. + 8` is readable and `dst + q·ld_dst .. + 8` writable for
/// j, q < 8, and the two do not overlap.
#[target_feature(enable = "avx")]
pub unsafe fn transpose8(src: *const f32, ld_src: usize, dst: *mut f32, ld_dst: usize) {
    // SAFETY (whole body): every load and store is one of the 8-float rows the contract names.
    unsafe {
        let r: [__m256; 8] = std::array::from_fn(|j| _mm256_loadu_ps(src.add(j * ld_src)));
        for (q, v) in transposed8(r).into_iter().enumerate() {
            _mm256_storeu_ps(dst.add(q * ld_dst), v);
        }
    }
}

/// Packs `blocks` x 8 columns of 6 rows of A into a 6-row A panel (column p's 6 entries at `dst + 6·p`), each
/// scaled by `alpha`: per 8 columns, 6 row loads, a register transpose (two zero rows below) and 8 stores.
/// Row i's columns are the floats at `rows[i]`, `rows[i] + 1`, ... Columns 0..7 of a block are stored 8
/// lanes wide in order, each store's 2 surplus lanes landing on the next column's first 2 entries before
/// that column's own store overwrites them; the last column is stored as 4 + 2 lanes, so nothing is
/// written past the block.
///
/// # Safety
/// The CPU supports AVX; `rows[i] .. + 8·blocks` is readable for i < 6 and `dst .. + 6·8·blocks` writable,
/// not overlapping any row.
#[target_feature(enable = "avx")]
pub unsafe fn pack_a6(rows: &[*const f32; 6], blocks: usize, alpha: f32, dst: *mut f32) {
    let a = _mm256_set1_ps(alpha);
    // SAFETY (whole body): block t reads columns 8t..8t + 8 of each row and writes floats 48t..48t + 48 of
    // dst: column q < 7's store covers 48t + 6q .. + 8 ≤ 48t + 44, the last one 48t + 42 .. + 6.
    unsafe {
        for t in 0..blocks {
            let mut r = [_mm256_setzero_ps(); 8];
            for (i, row) in rows.iter().enumerate() {
                r[i] = _mm256_mul_ps(a, _mm256_loadu_ps(row.add(8 * t)));
            }
            let c = transposed8(r);
            let d = dst.add(48 * t);
            for (q, &v) in c[..7].iter().enumerate() {
                _mm256_storeu_ps(d.add(6 * q), v);
            }
            _mm_storeu_ps(d.add(42), _mm256_castps256_ps128(c[7]));
            _mm_store_sd(
                d.add(46) as *mut f64,
                _mm_castps_pd(_mm256_extractf128_ps::<1>(c[7])),
            );
        }
    }
}

/// The transpose of 8 rows of 8 floats held in registers (row q of the result is column q of `r`), by three
/// shuffle stages (32-bit and 64-bit interleaves within 128-bit lanes, then the lanes).
#[target_feature(enable = "avx")]
#[inline]
fn transposed8(r: [__m256; 8]) -> [__m256; 8] {
    // per 128-bit lane, rows a = 2i, b = 2i + 1: t[2i] = (a0 b0 a1 b1), t[2i + 1] = (a2 b2 a3 b3)
    let mut t = [_mm256_setzero_ps(); 8];
    for i in 0..4 {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // u[4g + c], per lane: rows 4g..4g + 4 at column c (lane 0) and c + 4 (lane 1)
    let mut u = [_mm256_setzero_ps(); 8];
    for g in 0..2 {
        let (t0, t1, t2, t3) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        u[4 * g] = _mm256_shuffle_ps::<0x44>(t0, t2);
        u[4 * g + 1] = _mm256_shuffle_ps::<0xee>(t0, t2);
        u[4 * g + 2] = _mm256_shuffle_ps::<0x44>(t1, t3);
        u[4 * g + 3] = _mm256_shuffle_ps::<0xee>(t1, t3);
    }
    // 0x20 joins the low lanes of rows 0..4 and 4..8 (columns 0..4), 0x31 the high ones (columns 4..8)
    let mut out = [_mm256_setzero_ps(); 8];
    for c in 0..4 {
        out[c] = _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c]);
        out[c + 4] = _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c]);
    }
    out
}
