//! GPU LSD radix sort of 64-bit keys (two `u32` words: `hi` = tile id, `lo` = depth bits)
//! with `u32` values, a GPU exclusive scan, per-tile ranges, and their CPU twins.
//!
//! Design (lavapipe-first, portable): 4-bit digits; each thread owns a contiguous run of
//! 64 elements and counts its digits privately (`sort_count`); one exclusive scan over the
//! digit-major histogram `hist[digit · runs + run]` (`sort_scan`) gives each run's first
//! slot per digit; the scatter walks the run in order (`sort_scatter`). An 8-bit-digit
//! variant with 256-key runs halves the passes but measured slower at ≥ 1M keys on
//! lavapipe ([`SortVariant`]). Every step is
//! deterministic and stable, so the result equals a stable CPU sort exactly. No shared
//! memory (slow on lavapipe, DESIGN §7) and no subgroup size is assumed.

use super::reference::{bin, Splat};
use crate::gpu::{self, Buffer, Context, Recorder};
use crate::Result;

/// Elements per thread in the count/scatter kernels (`RUN` in the shaders).
const RUN: u32 = 64;
/// Elements per thread in the scan kernels (`BLOCK` in `sort_scan.wgsl`).
const BLOCK: u32 = 256;
/// Longest array the scan's single-thread top level handles.
const TOP_MAX: u32 = 1024;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SortParams {
    n: u32,
    runs: u32,
    shift: u32,
    use_hi: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ScanParams {
    m: u32,
    pad: [u32; 3],
}

/// Exclusive prefix sum of `u32` on the GPU (wrapping on overflow), in levels.
pub struct Scan {
    levels: Vec<Buffer<u32>>,
    capacity: u32,
}

fn level_lens(m: u32) -> Vec<u32> {
    let mut lens = vec![];
    let mut len = m;
    while len > TOP_MAX {
        len = len.div_ceil(BLOCK);
        lens.push(len);
    }
    lens
}

impl Scan {
    /// Scratch for arrays of up to `capacity` elements.
    pub fn new(ctx: &Context, capacity: u32) -> Result<Scan> {
        let levels = level_lens(capacity)
            .into_iter()
            .map(|l| ctx.buffer_uninit::<u32>(l as usize))
            .collect::<Result<_>>()?;
        Ok(Scan { levels, capacity })
    }

    /// Largest `m` this scratch handles.
    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// Device bytes of scratch.
    pub fn device_bytes(&self) -> u64 {
        self.levels.iter().map(|b| b.device_bytes()).sum()
    }

    /// Records an in-place exclusive scan of `data[0..m]`.
    pub fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        data: &'a Buffer<u32>,
        m: u32,
    ) -> Result<()> {
        if m > self.capacity || m as usize > data.len() {
            return Err(crate::Error::Gpu(format!(
                "scan of {m} elements exceeds its capacity {} or buffer {}",
                self.capacity,
                data.len()
            )));
        }
        if m == 0 {
            return Ok(());
        }
        let ctx = rec.ctx();
        let reduce = ctx.kernel::<ScanParams>(gpu::shaders::SORT_SCAN, "reduce", 2)?;
        let top = ctx.kernel::<ScanParams>(gpu::shaders::SORT_SCAN, "top", 2)?;
        let down = ctx.kernel::<ScanParams>(gpu::shaders::SORT_SCAN, "down", 2)?;
        let lens = level_lens(m);
        let mut chain: Vec<(&Buffer<u32>, u32)> = vec![(data, m)];
        for (i, &l) in lens.iter().enumerate() {
            chain.push((&self.levels[i], l));
        }
        let p = |m: u32| ScanParams { m, pad: [0; 3] };
        for w in chain.windows(2) {
            let (a, am) = w[0];
            let (b, _) = w[1];
            rec.dispatch(
                &reduce,
                &[a.bind(), b.bind()],
                &p(am),
                gpu::groups_for(am.div_ceil(BLOCK), 64),
            )?;
        }
        let (last, lm) = *chain.last().unwrap();
        rec.dispatch(&top, &[last.bind(), last.bind()], &p(lm), [1, 1, 1])?;
        for w in chain.windows(2).rev() {
            let (a, am) = w[0];
            let (b, _) = w[1];
            rec.dispatch(
                &down,
                &[a.bind(), b.bind()],
                &p(am),
                gpu::groups_for(am.div_ceil(BLOCK), 64),
            )?;
        }
        Ok(())
    }
}

/// CPU twin of [`Scan`]: exclusive prefix sum, wrapping.
pub fn exclusive_scan_cpu(data: &mut [u32]) {
    let mut acc = 0u32;
    for v in data {
        let x = *v;
        *v = acc;
        acc = acc.wrapping_add(x);
    }
}

/// Keys and values sorted together on the GPU: `hi`/`lo` key words and `vals`, each of at
/// least `n` elements.
pub struct SortBuffers<'a> {
    /// High key words (tile ids).
    pub hi: &'a Buffer<u32>,
    /// Low key words (depth bits).
    pub lo: &'a Buffer<u32>,
    /// Values (Gaussian ids).
    pub vals: &'a Buffer<u32>,
}

/// Digit width and run length of the sort kernels; both give identical results.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SortVariant {
    /// 4-bit digits, 64 keys per thread (`sort_count`/`sort_scatter`): 16 private
    /// counters, many threads — for GPUs.
    Digit4,
    /// 8-bit digits, 256 keys per thread (`sort_count8`/`sort_scatter8`): half the passes
    /// but 256 private counters per thread. Measured on lavapipe (`gala-train bench sort`,
    /// best of 5): 8.9 vs 10.2 ms at 100k keys, but 168 vs 148 ms at 1M and 415 vs 278 ms
    /// at 2M, so it is not the default anywhere; kept, tested, for devices where it wins.
    Digit8,
}

impl SortVariant {
    /// The variant for a device (4-bit everywhere until a device measures otherwise);
    /// `GALA_SORT_VARIANT=4|8` overrides.
    pub fn for_device(_info: &gpu::DeviceInfo) -> SortVariant {
        match std::env::var("GALA_SORT_VARIANT").as_deref() {
            Ok("8") => SortVariant::Digit8,
            _ => SortVariant::Digit4,
        }
    }
    /// Bits per digit.
    pub fn bits(self) -> u32 {
        match self {
            SortVariant::Digit4 => 4,
            SortVariant::Digit8 => 8,
        }
    }
    /// Keys per thread.
    pub fn run(self) -> u32 {
        match self {
            SortVariant::Digit4 => RUN,
            SortVariant::Digit8 => 256,
        }
    }
    fn shaders(self) -> (&'static [u32], &'static [u32]) {
        match self {
            SortVariant::Digit4 => (gpu::shaders::SORT_COUNT, gpu::shaders::SORT_SCATTER),
            SortVariant::Digit8 => (gpu::shaders::SORT_COUNT8, gpu::shaders::SORT_SCATTER8),
        }
    }
    /// `(count, scatter)` of the one-word key–value sort (`sort_scatter_kv*`).
    pub(crate) fn kv_shaders(self) -> (&'static [u32], &'static [u32]) {
        match self {
            SortVariant::Digit4 => (gpu::shaders::SORT_COUNT, gpu::shaders::SORT_SCATTER_KV),
            SortVariant::Digit8 => (gpu::shaders::SORT_COUNT8, gpu::shaders::SORT_SCATTER_KV8),
        }
    }
}

/// Scratch for sorting up to `capacity` pairs.
pub struct RadixSort {
    tmp_hi: Buffer<u32>,
    tmp_lo: Buffer<u32>,
    tmp_vals: Buffer<u32>,
    hist: Buffer<u32>,
    scan: Scan,
    capacity: u32,
    variant: SortVariant,
}

impl RadixSort {
    /// Scratch for up to `capacity` pairs: 3 temporary words per pair plus 1/4 word of
    /// histogram.
    pub fn new(ctx: &Context, capacity: u32) -> Result<RadixSort> {
        RadixSort::with_variant(ctx, capacity, SortVariant::for_device(ctx.info()))
    }

    /// Scratch for a given kernel variant (tests check both on any device).
    pub fn with_variant(ctx: &Context, capacity: u32, variant: SortVariant) -> Result<RadixSort> {
        let cap = capacity.max(1);
        let hist_len = (1u32 << variant.bits()) * cap.div_ceil(variant.run());
        Ok(RadixSort {
            tmp_hi: ctx.buffer_uninit(cap as usize)?,
            tmp_lo: ctx.buffer_uninit(cap as usize)?,
            tmp_vals: ctx.buffer_uninit(cap as usize)?,
            hist: ctx.buffer_uninit(hist_len as usize)?,
            scan: Scan::new(ctx, hist_len)?,
            capacity: cap,
            variant,
        })
    }

    /// Largest `n` this scratch sorts.
    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    /// The kernel variant in use.
    pub fn variant(&self) -> SortVariant {
        self.variant
    }

    /// Device bytes of scratch.
    pub fn device_bytes(&self) -> u64 {
        self.tmp_hi.device_bytes() * 3 + self.hist.device_bytes()
    }

    /// Records a stable sort of the first `n` pairs by `(hi, lo)`, considering only the low
    /// `hi_bits` of `hi` and the low `lo_bits` of `lo` (higher bits must be zero or the
    /// order is by the considered bits only). The result is left in `bufs`.
    pub fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        bufs: &SortBuffers<'a>,
        n: u32,
        hi_bits: u32,
        lo_bits: u32,
    ) -> Result<()> {
        if n > self.capacity
            || [bufs.hi.len(), bufs.lo.len(), bufs.vals.len()]
                .iter()
                .any(|&l| l < n as usize)
        {
            return Err(crate::Error::Gpu(format!(
                "sort of {n} pairs exceeds its capacity {} or the buffers",
                self.capacity
            )));
        }
        if n <= 1 {
            return Ok(());
        }
        let ctx = rec.ctx();
        let (count_spv, scatter_spv) = self.variant.shaders();
        let count = ctx.kernel::<SortParams>(count_spv, "main", 3)?;
        let scatter = ctx.kernel::<SortParams>(scatter_spv, "main", 7)?;
        let runs = n.div_ceil(self.variant.run());
        let bins = 1u32 << self.variant.bits();
        let groups = gpu::groups_for(runs, 64);
        let mut passes = vec![];
        for s in (0..lo_bits.min(32)).step_by(self.variant.bits() as usize) {
            passes.push((s, 0u32));
        }
        for s in (0..hi_bits.min(32)).step_by(self.variant.bits() as usize) {
            passes.push((s, 1u32));
        }
        let primary = [bufs.hi, bufs.lo, bufs.vals];
        let temp = [&self.tmp_hi, &self.tmp_lo, &self.tmp_vals];
        for (i, &(shift, use_hi)) in passes.iter().enumerate() {
            let (src, dst) = if i % 2 == 0 {
                (primary, temp)
            } else {
                (temp, primary)
            };
            let p = SortParams {
                n,
                runs,
                shift,
                use_hi,
            };
            rec.dispatch(
                &count,
                &[src[0].bind(), src[1].bind(), self.hist.bind()],
                &p,
                groups,
            )?;
            self.scan.record(rec, &self.hist, bins * runs)?;
            rec.dispatch(
                &scatter,
                &[
                    src[0].bind(),
                    src[1].bind(),
                    src[2].bind(),
                    dst[0].bind(),
                    dst[1].bind(),
                    dst[2].bind(),
                    self.hist.bind(),
                ],
                &p,
                groups,
            )?;
        }
        if passes.len() % 2 == 1 {
            for k in 0..3 {
                rec.copy_range(temp[k], 0, primary[k], 0, n as usize)?;
            }
        }
        Ok(())
    }
}

/// CPU twin of [`RadixSort`]: a stable sort of `(hi, lo, val)` triples by `(hi, lo)`.
pub fn sort_pairs_cpu(hi: &[u32], lo: &[u32], vals: &[u32]) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let mut order: Vec<u32> = (0..hi.len() as u32).collect();
    order.sort_by_key(|&i| ((hi[i as usize] as u64) << 32) | lo[i as usize] as u64);
    (
        order.iter().map(|&i| hi[i as usize]).collect(),
        order.iter().map(|&i| lo[i as usize]).collect(),
        order.iter().map(|&i| vals[i as usize]).collect(),
    )
}

/// Sorts on the GPU in one submission (for tests and one-off use): returns the sorted
/// `(hi, lo, vals)`.
pub fn sort_pairs_gpu(
    ctx: &Context,
    hi: &[u32],
    lo: &[u32],
    vals: &[u32],
    hi_bits: u32,
) -> Result<(Vec<u32>, Vec<u32>, Vec<u32>)> {
    sort_pairs_gpu_with(
        ctx,
        hi,
        lo,
        vals,
        hi_bits,
        SortVariant::for_device(ctx.info()),
    )
}

/// [`sort_pairs_gpu`] with an explicit kernel variant.
pub fn sort_pairs_gpu_with(
    ctx: &Context,
    hi: &[u32],
    lo: &[u32],
    vals: &[u32],
    hi_bits: u32,
    variant: SortVariant,
) -> Result<(Vec<u32>, Vec<u32>, Vec<u32>)> {
    let n = hi.len();
    if lo.len() != n || vals.len() != n {
        return Err(crate::Error::invalid(
            "sort: key and value arrays differ in length",
        ));
    }
    let (bh, bl, bv) = (ctx.upload(hi)?, ctx.upload(lo)?, ctx.upload(vals)?);
    let sort = RadixSort::with_variant(ctx, n as u32, variant)?;
    let mut rec = ctx.record()?;
    let bufs = SortBuffers {
        hi: &bh,
        lo: &bl,
        vals: &bv,
    };
    sort.record(&mut rec, &bufs, n as u32, hi_bits, 32)?;
    rec.submit_wait()?;
    Ok((bh.read(ctx)?, bl.read(ctx)?, bv.read(ctx)?))
}

/// Number of significant bits of `x` (0 for 0): the `hi_bits` for tile ids below `x + 1`.
pub fn bits_for(x: u32) -> u32 {
    32 - x.leading_zeros()
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct RangeParams {
    n: u32,
    n_tiles: u32,
    pad: [u32; 2],
}

/// Records per-tile `[start, end)` ranges of the first `n` entries of `sorted_tiles` into
/// `ranges` (`[n_tiles][2]` as `u32`, zeroed here first).
pub fn record_tile_ranges<'a>(
    rec: &mut Recorder<'a>,
    sorted_tiles: &'a Buffer<u32>,
    n: u32,
    ranges: &'a Buffer<[u32; 2]>,
) -> Result<()> {
    let ctx = rec.ctx();
    let k = ctx.kernel::<RangeParams>(gpu::shaders::SORT_RANGES, "main", 2)?;
    rec.fill(ranges, 0);
    let p = RangeParams {
        n,
        n_tiles: ranges.len() as u32,
        pad: [0; 2],
    };
    rec.dispatch(
        &k,
        &[sorted_tiles.bind(), ranges.bind()],
        &p,
        gpu::groups_for(n, 64),
    )
}

/// CPU twin of [`record_tile_ranges`].
pub fn tile_ranges_cpu(sorted_tiles: &[u32], n_tiles: usize) -> Vec<[u32; 2]> {
    let mut ranges = vec![[0u32; 2]; n_tiles];
    for (i, &t) in sorted_tiles.iter().enumerate() {
        let Some(r) = ranges.get_mut(t as usize) else {
            continue;
        };
        if i == 0 || sorted_tiles[i - 1] != t {
            r[0] = i as u32;
        }
        r[1] = i as u32 + 1;
    }
    ranges
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BinParams {
    n: u32,
    tiles_x: u32,
    tiles_y: u32,
    pad: u32,
}

/// Projected splats as the binning kernels read them (structure of arrays, gsplat's
/// layout): screen centres `[N][2]` pixels, half extents `[N][2]` whole pixels (0 = culled),
/// camera depths `[N]`.
#[derive(Clone, Copy)]
pub struct SplatRefs<'a> {
    /// Screen-space centres, pixels.
    pub means2d: &'a Buffer<[f32; 2]>,
    /// Half extents, pixels; `[0, 0]` for a culled splat.
    pub radii: &'a Buffer<[i32; 2]>,
    /// Camera-space depths (positive).
    pub depths: &'a Buffer<f32>,
}

/// Records the per-splat tile counts of the first `n` splats into `offsets[0..n]` and
/// scans them, so `offsets[i]` is splat `i`'s first intersection and `offsets[n]` the total
/// (`offsets` and `scan` must hold `n + 1`).
pub fn record_bin_count<'a>(
    rec: &mut Recorder<'a>,
    splats: SplatRefs<'a>,
    n: u32,
    tiles: (u32, u32),
    offsets: &'a Buffer<u32>,
    scan: &'a Scan,
) -> Result<()> {
    if offsets.len() < n as usize + 1 {
        return Err(crate::Error::Gpu("bin offsets need n + 1 entries".into()));
    }
    let ctx = rec.ctx();
    let k = ctx.kernel::<BinParams>(gpu::shaders::SORT_BIN_COUNT, "main", 3)?;
    let p = BinParams {
        n,
        tiles_x: tiles.0,
        tiles_y: tiles.1,
        pad: 0,
    };
    rec.dispatch(
        &k,
        &[splats.means2d.bind(), splats.radii.bind(), offsets.bind()],
        &p,
        gpu::groups_for(n + 1, 64),
    )?;
    scan.record(rec, offsets, n + 1)
}

/// Records the unsorted intersections of the first `n` splats: key words (`hi` = tile id
/// row-major, `lo` = depth bits) and splat ids, at the offsets of [`record_bin_count`].
#[allow(clippy::too_many_arguments)]
pub fn record_bin_emit<'a>(
    rec: &mut Recorder<'a>,
    splats: SplatRefs<'a>,
    n: u32,
    tiles: (u32, u32),
    offsets: &'a Buffer<u32>,
    out: &SortBuffers<'a>,
) -> Result<()> {
    let ctx = rec.ctx();
    let k = ctx.kernel::<BinParams>(gpu::shaders::SORT_BIN_EMIT, "main", 7)?;
    let p = BinParams {
        n,
        tiles_x: tiles.0,
        tiles_y: tiles.1,
        pad: 0,
    };
    rec.dispatch(
        &k,
        &[
            splats.means2d.bind(),
            splats.radii.bind(),
            splats.depths.bind(),
            offsets.bind(),
            out.hi.bind(),
            out.lo.bind(),
            out.vals.bind(),
        ],
        &p,
        gpu::groups_for(n, 64),
    )
}

/// CPU twin of [`record_bin_count`] + [`record_bin_emit`]: `(offsets [n + 1], hi, lo, ids)`.
/// The kernels bin as the reference rasterizer does, so this is its binning before the
/// sort ([`bin::tile_counts`], [`bin::isect_pairs`]) on the same splats.
pub fn bin_cpu(
    means2d: &[[f32; 2]],
    radii: &[[i32; 2]],
    depths: &[f32],
    tiles: (u32, u32),
) -> (Vec<u32>, Vec<u32>, Vec<u32>, Vec<u32>) {
    let splats: Vec<Splat<f32>> = (0..means2d.len())
        .map(|i| Splat {
            mean2d: means2d[i],
            conic: [0.0; 3],
            depth: depths[i],
            opacity: 0.0,
            radius: radii[i],
        })
        .collect();
    let (counts, mut offsets) = bin::tile_counts(&splats, tiles.0, tiles.1);
    offsets.push(offsets.last().map_or(0, |o| o + counts[counts.len() - 1]));
    let (keys, ids) = bin::isect_pairs(&splats, tiles.0, tiles.1);
    let hi = keys.iter().map(|&k| (k >> 32) as u32).collect();
    let lo = keys.iter().map(|&k| k as u32).collect();
    (offsets, hi, lo, ids)
}
