//! The one place with `unsafe`: AVX2+FMA kernels selected at run time.
//!
//! Why (measured with `gala-train model bench`, see docs/model-file.md): Rust never fuses
//! `a*b+c` into FMA and the baseline x86_64 target has only SSE2, so the portable kernels
//! reach a fraction of the FMA peak. Building the whole crate with `-C target-cpu=native`
//! is not something a library can impose on its users, so the fast path is chosen at run
//! time from CPUID, and only after CPUID (and the OS, via XGETBV) confirm AVX2, FMA and
//! F16C is the [`Simd`] token able to name it. The unsafe code is: the XGETBV read, calls
//! into `#[target_feature]` functions (sound because the token proves the features), and
//! unaligned vector loads/stores whose bounds are checked by assertions up front.
#![allow(unsafe_code)]

use crate::kernels::{Init, Weights};
use crate::BLOCK;

/// Which kernels evaluate the head. Obtain with [`Simd::detect`] (fastest supported by
/// this CPU) or [`Simd::portable`] (plain Rust everywhere; the reference for the others).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Simd(Level);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Level {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
}

impl Simd {
    /// Portable kernels only.
    pub const fn portable() -> Self {
        Simd(Level::Portable)
    }

    /// The fastest kernels this CPU and OS support.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if x86::avx2_fma_f16c() {
                return Simd(Level::Avx2Fma);
            }
        }
        Simd(Level::Portable)
    }

    /// Short name (`"portable"`, `"avx2+fma"`).
    pub fn name(&self) -> &'static str {
        match self.0 {
            Level::Portable => "portable",
            #[cfg(target_arch = "x86_64")]
            Level::Avx2Fma => "avx2+fma",
        }
    }

    /// Peak-throughput probe for benchmarks: `iters` rounds of 10 independent vector
    /// multiply-add chains with this level's instructions. Returns the floating-point
    /// operations performed and a checksum (keep it, so the work is not optimised away).
    pub fn peak_probe(&self, iters: u32) -> (u64, f32) {
        match self.0 {
            Level::Portable => {
                let mut a = [[1.0f32; 4]; 10];
                for _ in 0..iters {
                    for acc in a.iter_mut() {
                        for v in acc.iter_mut() {
                            *v = *v * 0.999_999 + 1e-7;
                        }
                    }
                }
                (iters as u64 * 10 * 4 * 2, a.iter().flatten().sum())
            }
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the level proves AVX2+FMA.
            Level::Avx2Fma => unsafe { x86::fma_probe(iters) },
        }
    }

    /// Runs `f` with the kernels of this level; `f` is inlined into a function compiled
    /// with the level's target features so its element-wise loops use them too.
    #[inline(always)]
    pub(crate) fn dispatch<R>(&self, f: impl FnOnce(&dyn Matmul) -> R) -> R {
        match self.0 {
            Level::Portable => f(&Portable),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Level::Avx2Fma` is only constructed after `avx2_fma_f16c()`.
            Level::Avx2Fma => unsafe { x86::with_features(f) },
        }
    }
}

/// A matrix-times-block kernel (see `kernels::matmul` for the contract).
pub(crate) trait Matmul {
    #[allow(clippy::too_many_arguments)]
    fn matmul(
        &self,
        w: Weights<'_>,
        n_out: usize,
        n_in: usize,
        x: &[f32],
        init: Init<'_>,
        out: &mut [f32],
        relu: bool,
    );
}

struct Portable;

impl Matmul for Portable {
    fn matmul(
        &self,
        w: Weights<'_>,
        n_out: usize,
        n_in: usize,
        x: &[f32],
        init: Init<'_>,
        out: &mut [f32],
        relu: bool,
    ) {
        crate::kernels::matmul(w, n_out, n_in, x, init, out, relu)
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use core::arch::x86_64::*;

    pub(super) fn avx2_fma_f16c() -> bool {
        let l1 = __cpuid(1);
        let osxsave = l1.ecx & (1 << 27) != 0;
        let avx = l1.ecx & (1 << 28) != 0;
        let fma = l1.ecx & (1 << 12) != 0;
        let f16c = l1.ecx & (1 << 29) != 0;
        if !(osxsave && avx && fma && f16c) {
            return false;
        }
        if __cpuid(0).eax < 7 {
            return false;
        }
        let avx2 = __cpuid_count(7, 0).ebx & (1 << 5) != 0;
        // SAFETY: OSXSAVE is set, so XGETBV is available.
        let xcr0 = unsafe { xgetbv0() };
        // The OS saves XMM and YMM state.
        avx2 && xcr0 & 0b110 == 0b110
    }

    #[target_feature(enable = "xsave")]
    unsafe fn xgetbv0() -> u64 {
        _xgetbv(0)
    }

    /// # Safety
    /// The CPU must support AVX2, FMA and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn with_features<R>(f: impl FnOnce(&dyn Matmul) -> R) -> R {
        f(&Avx2)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn fma_probe(iters: u32) -> (u64, f32) {
        let mut a = [_mm256_set1_ps(1.0); 10];
        let m = _mm256_set1_ps(0.999_999);
        let c = _mm256_set1_ps(1e-7);
        for _ in 0..iters {
            for v in a.iter_mut() {
                *v = _mm256_fmadd_ps(*v, m, c);
            }
        }
        let mut s = _mm256_setzero_ps();
        for v in a {
            s = _mm256_add_ps(s, v);
        }
        let mut out = [0f32; 8];
        _mm256_storeu_ps(out.as_mut_ptr(), s);
        (iters as u64 * 10 * 8 * 2, out.iter().sum())
    }

    struct Avx2;

    impl Matmul for Avx2 {
        fn matmul(
            &self,
            w: Weights<'_>,
            n_out: usize,
            n_in: usize,
            x: &[f32],
            init: Init<'_>,
            out: &mut [f32],
            relu: bool,
        ) {
            // SAFETY: an `Avx2` exists only inside `with_features`, i.e. on a CPU with the
            // features; the kernels check every slice length before any pointer access.
            unsafe {
                match w {
                    Weights::F32(w) => matmul_f32(w, n_out, n_in, x, init, out, relu),
                    Weights::I8 { q, scale } => {
                        matmul_i8(q, scale, n_out, n_in, x, init, out, relu)
                    }
                }
            }
        }
    }

    const ROWS: usize = 4;
    const CHUNK: usize = 64;

    #[inline(always)]
    unsafe fn store_finish(
        a0: __m256,
        a1: __m256,
        scale: f32,
        o: usize,
        init: Init<'_>,
        out: &mut [f32],
        relu: bool,
    ) {
        let mut tmp = [0f32; BLOCK];
        _mm256_storeu_ps(tmp.as_mut_ptr(), a0);
        _mm256_storeu_ps(tmp.as_mut_ptr().add(8), a1);
        crate::kernels::finish(&tmp, scale, o, init, &mut out[o * BLOCK..][..BLOCK], relu);
    }

    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn matmul_f32(
        w: &[f32],
        n_out: usize,
        n_in: usize,
        x: &[f32],
        init: Init<'_>,
        out: &mut [f32],
        relu: bool,
    ) {
        assert!(w.len() >= n_out * n_in && x.len() >= n_in * BLOCK && out.len() >= n_out * BLOCK);
        let xp = x.as_ptr();
        let wp = w.as_ptr();
        let mut o = 0;
        while o + ROWS <= n_out {
            let mut a = [_mm256_setzero_ps(); 2 * ROWS];
            let rows = [
                wp.add(o * n_in),
                wp.add((o + 1) * n_in),
                wp.add((o + 2) * n_in),
                wp.add((o + 3) * n_in),
            ];
            for i in 0..n_in {
                let x0 = _mm256_loadu_ps(xp.add(i * BLOCK));
                let x1 = _mm256_loadu_ps(xp.add(i * BLOCK + 8));
                for r in 0..ROWS {
                    let wv = _mm256_broadcast_ss(&*rows[r].add(i));
                    a[2 * r] = _mm256_fmadd_ps(wv, x0, a[2 * r]);
                    a[2 * r + 1] = _mm256_fmadd_ps(wv, x1, a[2 * r + 1]);
                }
            }
            for r in 0..ROWS {
                store_finish(a[2 * r], a[2 * r + 1], 1.0, o + r, init, out, relu);
            }
            o += ROWS;
        }
        while o < n_out {
            let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
            for i in 0..n_in {
                let wv = _mm256_broadcast_ss(&*wp.add(o * n_in + i));
                a0 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(xp.add(i * BLOCK)), a0);
                a1 = _mm256_fmadd_ps(wv, _mm256_loadu_ps(xp.add(i * BLOCK + 8)), a1);
            }
            store_finish(a0, a1, 1.0, o, init, out, relu);
            o += 1;
        }
    }

    /// Int8 rows are widened to f32 a chunk at a time (vector sign-extend + convert) into
    /// a 1 KiB stack buffer, so the multiply-add loop is the same as for f32.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    unsafe fn matmul_i8(
        q: &[u8],
        scale: &[f32],
        n_out: usize,
        n_in: usize,
        x: &[f32],
        init: Init<'_>,
        out: &mut [f32],
        relu: bool,
    ) {
        assert!(
            q.len() >= n_out * n_in
                && scale.len() >= n_out
                && x.len() >= n_in * BLOCK
                && out.len() >= n_out * BLOCK
        );
        let xp = x.as_ptr();
        let qp = q.as_ptr();
        let mut wbuf = [[0f32; CHUNK]; ROWS];
        let mut o = 0;
        while o < n_out {
            let nr = (n_out - o).min(ROWS);
            let mut a = [_mm256_setzero_ps(); 2 * ROWS];
            let mut i0 = 0;
            while i0 < n_in {
                let len = (n_in - i0).min(CHUNK);
                for r in 0..nr {
                    let src = qp.add((o + r) * n_in + i0);
                    let dst = wbuf[r].as_mut_ptr();
                    let mut j = 0;
                    while j + 8 <= len {
                        let b = _mm_loadl_epi64(src.add(j) as *const __m128i);
                        let v = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(b));
                        _mm256_storeu_ps(dst.add(j), v);
                        j += 8;
                    }
                    while j < len {
                        *dst.add(j) = *src.add(j) as i8 as f32;
                        j += 1;
                    }
                }
                for j in 0..len {
                    let i = i0 + j;
                    let x0 = _mm256_loadu_ps(xp.add(i * BLOCK));
                    let x1 = _mm256_loadu_ps(xp.add(i * BLOCK + 8));
                    for r in 0..ROWS {
                        // Rows past `nr` multiply stale buffer data and are never stored.
                        let wv = _mm256_set1_ps(wbuf[r][j]);
                        a[2 * r] = _mm256_fmadd_ps(wv, x0, a[2 * r]);
                        a[2 * r + 1] = _mm256_fmadd_ps(wv, x1, a[2 * r + 1]);
                    }
                }
                i0 += len;
            }
            for r in 0..nr {
                store_finish(a[2 * r], a[2 * r + 1], scale[o + r], o + r, init, out, relu);
            }
            o += nr;
        }
    }
}
