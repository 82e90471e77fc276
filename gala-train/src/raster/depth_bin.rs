//! Depth-first binning: Gaussians are sorted by depth **once per Gaussian** (an LSD radix
//! sort of N 24-bit [`super::depth_key`]s), then a stable counting pass over the tiles
//! places every tile–Gaussian intersection directly at its final slot. It replaces "emit all
//! intersections with 64-bit (tile, depth) keys, radix-sort them" ([`super::sort`], kept as
//! the baseline variant [`BinVariant::RadixAll`]), and gives the same lists exactly.
//!
//! Steps (all deterministic, no atomics, no shared memory — lavapipe-first, DESIGN §7):
//! 1. `bin_depth_keys`: key = the depth key (culled: `2^24 − 1`), value = index; also
//!    each Gaussian's packed tile rectangle, read in index order (the walks gather it).
//! 2. the depth sort: 24 / b passes of `sort_count` + scan + `sort_scatter_kv` with b-bit
//!    digits ([`depth_sort_variant`]: 8 on lavapipe, 4 elsewhere).
//! 3. `bin_tile_count`: the sorted Gaussians in chunks of `run`; thread `r` counts its
//!    chunk's intersections per tile into `hist[tile · chunks + r]`; one exclusive scan.
//! 4. `bin_tile_emit`: the same walk writes each id at its slot (bumping it): within a tile
//!    chunks come in order and each chunk in depth order, so each tile's list is sorted by
//!    (depth key, index) — the stable `(tile << 32 | depth key)` order of the twin.
//! 5. `bin_tile_ranges`: per-tile `[start, end)` read off the histogram (no ranges pass
//!    over the intersections, no tile keys stored).
//!
//! Work: 3 or 6 passes over N keys plus two walks over the intersections, against 11 passes
//! over all intersections (at 320×240) for the baseline; memory: 1 word per intersection
//! plus `tiles · chunks` words, against 6.

use super::sort::{Scan, SortVariant, SplatRefs};
use crate::gpu::{self, Buffer, Context, Recorder};
use crate::Result;

/// Digit width of the depth sort on `info`; `GALA_SORT_VARIANT=4|8` overrides. On
/// lavapipe 8-bit digits (4 passes instead of 8) sort the keys and indices faster at every
/// size measured (`GALA_GPU_TRACE=1 bench raster`, depth sort medians: 100k Gaussians
/// 10.8 vs 12.5–15.6 ms under load, 1M 78 vs 128 ms; docs/gpu.md); GPUs keep 4 bits
/// (unmeasured).
pub fn depth_sort_variant(info: &gpu::DeviceInfo) -> SortVariant {
    match std::env::var("GALA_SORT_VARIANT").as_deref() {
        Ok("8") => SortVariant::Digit8,
        Ok("4") => SortVariant::Digit4,
        _ if info.is_cpu() => SortVariant::Digit8,
        _ => SortVariant::Digit4,
    }
}

/// Words of the depth sort's digit histogram for `n` keys (room for either digit width).
fn depth_hist_len(n: u32) -> u32 {
    [SortVariant::Digit4, SortVariant::Digit8]
        .iter()
        .map(|v| (1u32 << v.bits()) * n.div_ceil(v.run()))
        .max()
        .unwrap_or(1)
}

/// How the pipeline bins and sorts intersections; both give identical lists (both sort by
/// [`super::depth_key`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinVariant {
    /// Baseline: every intersection with a 64-bit (tile, depth) key, LSD radix sort of all
    /// of them (`sort_bin_emit` + [`super::sort::RadixSort`] + `sort_ranges`).
    RadixAll,
    /// [`DepthBinner`]: depth sorted once per Gaussian, then a stable counting pass over
    /// tiles. On lavapipe (`gala-train bench raster`, 100k Gaussians, 320×240):
    /// see docs/rasterizer.md.
    DepthFirst,
}

impl BinVariant {
    /// The variant for a device (`DepthFirst` everywhere until a device measures
    /// otherwise); `GALA_BIN_VARIANT=radix|depth` overrides.
    pub fn for_device(_info: &gpu::DeviceInfo) -> BinVariant {
        match std::env::var("GALA_BIN_VARIANT").as_deref() {
            Ok("radix") => BinVariant::RadixAll,
            _ => BinVariant::DepthFirst,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct BinParams {
    n: u32,
    tiles_x: u32,
    tiles_y: u32,
    run: u32,
    chunks: u32,
    pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SortParams {
    n: u32,
    runs: u32,
    shift: u32,
    use_hi: u32,
}

/// Gaussians per chunk of the tile pass for `n` Gaussians, `n_tiles` tiles and `total`
/// intersections: the histogram (`n_tiles · chunks` words) is kept near half the
/// intersections, and chunks hold at least 32 Gaussians. `GALA_BIN_RUN` overrides.
pub fn chunk_run(n: u32, n_tiles: u32, total: u32) -> u32 {
    if let Some(r) = std::env::var("GALA_BIN_RUN")
        .ok()
        .and_then(|s| s.parse::<u32>().ok())
    {
        return r.max(1);
    }
    let want = (2 * n as u64 * n_tiles as u64).div_ceil(total.max(1) as u64);
    want.clamp(32, n.max(32) as u64) as u32
}

/// Histogram words the tile pass needs.
pub fn hist_len(n: u32, n_tiles: u32, total: u32) -> u32 {
    n.max(1).div_ceil(chunk_run(n, n_tiles, total)) * n_tiles
}

/// Scratch for [`BinVariant::DepthFirst`] binning of up to `n_cap` Gaussians with a tile
/// histogram of up to `hist_cap` words.
pub struct DepthBinner {
    keys: Buffer<u32>,
    order: Buffer<u32>,
    tmp_keys: Buffer<u32>,
    tmp_order: Buffer<u32>,
    rects: Buffer<[u32; 2]>,
    rects_by_id: Buffer<[u32; 2]>,
    depth_hist: Buffer<u32>,
    hist: Buffer<u32>,
    scan: Scan,
    n_cap: u32,
    hist_cap: u32,
    run: Option<u32>,
    sort: Option<SortVariant>,
}

impl DepthBinner {
    /// Scratch for up to `n_cap` Gaussians and `hist_cap` histogram words.
    pub fn new(ctx: &Context, n_cap: u32, hist_cap: u32) -> Result<DepthBinner> {
        let n_cap = n_cap.max(1);
        let hist_cap = hist_cap.max(1);
        let dh = depth_hist_len(n_cap);
        Ok(DepthBinner {
            keys: ctx.buffer_uninit(n_cap as usize)?,
            order: ctx.buffer_uninit(n_cap as usize)?,
            tmp_keys: ctx.buffer_uninit(n_cap as usize)?,
            tmp_order: ctx.buffer_uninit(n_cap as usize)?,
            rects: ctx.buffer_uninit(n_cap as usize)?,
            rects_by_id: ctx.buffer_uninit(n_cap as usize)?,
            depth_hist: ctx.buffer_uninit(dh as usize)?,
            hist: ctx.buffer_uninit(hist_cap as usize)?,
            scan: Scan::new(ctx, dh.max(hist_cap))?,
            n_cap,
            hist_cap,
            run: None,
            sort: None,
        })
    }

    /// Fixes the depth sort's digit width (tests: both must give the same lists).
    pub fn with_sort_variant(mut self, v: SortVariant) -> DepthBinner {
        self.sort = Some(v);
        self
    }

    /// Fixes the chunk length of the tile pass (tests: results must not depend on it).
    pub fn with_run(mut self, run: u32) -> DepthBinner {
        self.run = Some(run.max(1));
        self
    }

    /// Whether this scratch handles `n` Gaussians with `hist` histogram words.
    pub fn fits(&self, n: u32, hist: u32) -> bool {
        n <= self.n_cap && hist <= self.hist_cap
    }

    /// Device bytes of scratch.
    pub fn device_bytes(&self) -> u64 {
        self.keys.device_bytes() * 4
            + self.rects.device_bytes() * 2
            + self.depth_hist.device_bytes()
            + self.hist.device_bytes()
            + self.scan.device_bytes()
    }

    /// Records the binning of the first `n` splats (`total` intersections, as
    /// [`super::sort::record_bin_count`] counted them): the sorted splat ids into
    /// `ids[0..total]` and per-tile `[start, end)` into `ranges` (`[tiles.0 · tiles.1]`).
    #[allow(clippy::too_many_arguments)]
    pub fn record<'a>(
        &'a self,
        rec: &mut Recorder<'a>,
        splats: SplatRefs<'a>,
        n: u32,
        tiles: (u32, u32),
        total: u32,
        ids: &'a Buffer<u32>,
        ranges: &'a Buffer<[u32; 2]>,
    ) -> Result<()> {
        let n_tiles = tiles.0 * tiles.1;
        let run = self.run.unwrap_or_else(|| chunk_run(n, n_tiles, total));
        let chunks = n.max(1).div_ceil(run);
        let hl = chunks * n_tiles;
        // Tile rectangles are packed as 16-bit coordinates (`bin_tile_count`).
        if tiles.0 >= 1 << 16 || tiles.1 >= 1 << 16 {
            return Err(crate::Error::invalid(
                "depth binning: over 65535 tiles per side",
            ));
        }
        if !self.fits(n, hl) || ids.len() < total as usize || ranges.len() < n_tiles as usize {
            return Err(crate::Error::Gpu(format!(
                "depth binning of {n} splats / {hl} histogram words exceeds its scratch \
                 ({} / {}) or the output buffers",
                self.n_cap, self.hist_cap
            )));
        }
        if n_tiles == 0 {
            return Ok(());
        }
        let ctx = rec.ctx();
        let p = BinParams {
            n,
            tiles_x: tiles.0,
            tiles_y: tiles.1,
            run,
            chunks,
            pad: [0; 3],
        };
        let mut order = &self.order;
        if n > 0 {
            let keys_k = ctx.kernel::<BinParams>(gpu::shaders::BIN_DEPTH_KEYS, "main", 6)?;
            rec.dispatch(
                &keys_k,
                &[
                    splats.radii.bind(),
                    splats.depths.bind(),
                    self.keys.bind(),
                    self.order.bind(),
                    splats.means2d.bind(),
                    self.rects_by_id.bind(),
                ],
                &p,
                gpu::groups_for(n, 64),
            )?;
            rec.timestamp("bin.keys");
            order = self.record_depth_sort(rec, n)?;
            rec.timestamp("bin.depth_sorted");
        }
        rec.fill(&self.hist, 0);
        let count = ctx.kernel::<BinParams>(gpu::shaders::BIN_TILE_COUNT, "main", 4)?;
        let emit = ctx.kernel::<BinParams>(gpu::shaders::BIN_TILE_EMIT, "main", 4)?;
        let rk = ctx.kernel::<BinParams>(gpu::shaders::BIN_TILE_RANGES, "main", 2)?;
        let walk = [
            order.bind(),
            self.rects_by_id.bind(),
            self.hist.bind(),
            self.rects.bind(),
        ];
        rec.dispatch(&count, &walk, &p, gpu::groups_for(chunks, 64))?;
        rec.timestamp("bin.counted");
        self.scan.record(rec, &self.hist, hl)?;
        rec.timestamp("bin.scanned");
        let walk_emit = [
            order.bind(),
            self.rects.bind(),
            self.hist.bind(),
            ids.bind(),
        ];
        rec.dispatch(&emit, &walk_emit, &p, gpu::groups_for(chunks, 64))?;
        rec.timestamp("bin.emitted");
        rec.dispatch(
            &rk,
            &[self.hist.bind(), ranges.bind()],
            &p,
            gpu::groups_for(n_tiles, 64),
        )
    }

    /// Stable sort of `keys[0..n]` with `order` as values (24 / b passes of b-bit digits,
    /// b = 4 or 8); returns the buffer the sorted values end in (`tmp_order` after an odd
    /// pass count).
    fn record_depth_sort<'a>(&'a self, rec: &mut Recorder<'a>, n: u32) -> Result<&'a Buffer<u32>> {
        let ctx = rec.ctx();
        let v = self.sort.unwrap_or_else(|| depth_sort_variant(ctx.info()));
        let (count_spv, scatter_spv) = v.kv_shaders();
        let count = ctx.kernel::<SortParams>(count_spv, "main", 3)?;
        let scatter = ctx.kernel::<SortParams>(scatter_spv, "main", 5)?;
        let (bits, bins) = (v.bits(), 1u32 << v.bits());
        let runs = n.div_ceil(v.run());
        let groups = gpu::groups_for(runs, 64);
        let primary = [&self.keys, &self.order];
        let temp = [&self.tmp_keys, &self.tmp_order];
        let passes = super::DEPTH_KEY_BITS.div_ceil(bits);
        for pass in 0..passes {
            let (src, dst) = if pass % 2 == 0 {
                (primary, temp)
            } else {
                (temp, primary)
            };
            let p = SortParams {
                n,
                runs,
                shift: bits * pass,
                use_hi: 0,
            };
            rec.dispatch(
                &count,
                &[src[0].bind(), src[0].bind(), self.depth_hist.bind()],
                &p,
                groups,
            )?;
            self.scan.record(rec, &self.depth_hist, bins * runs)?;
            rec.dispatch(
                &scatter,
                &[
                    src[0].bind(),
                    src[1].bind(),
                    dst[0].bind(),
                    dst[1].bind(),
                    self.depth_hist.bind(),
                ],
                &p,
                groups,
            )?;
        }
        Ok(if passes % 2 == 0 {
            &self.order
        } else {
            &self.tmp_order
        })
    }
}

/// Binning on the GPU in one submission (for tests): returns `(ids, ranges)` of the first
/// `n` splats with [`BinVariant::DepthFirst`] (`run`: chunk length, `sort`: the depth
/// sort's digit width; `None`: the defaults).
pub fn depth_bin_gpu(
    ctx: &Context,
    means2d: &[[f32; 2]],
    radii: &[[i32; 2]],
    depths: &[f32],
    tiles: (u32, u32),
    run: Option<u32>,
    sort: Option<SortVariant>,
) -> Result<(Vec<u32>, Vec<[u32; 2]>)> {
    let n = means2d.len() as u32;
    let (m, r, d) = (
        ctx.upload(means2d)?,
        ctx.upload(radii)?,
        ctx.upload(depths)?,
    );
    let (_, _, _, ids_cpu) = super::sort::bin_cpu(means2d, radii, depths, tiles);
    let total = ids_cpu.len() as u32;
    let n_tiles = tiles.0 * tiles.1;
    let hl = match run {
        Some(r) => n.max(1).div_ceil(r.max(1)) * n_tiles,
        None => hist_len(n, n_tiles, total),
    };
    let mut binner = DepthBinner::new(ctx, n, hl)?;
    if let Some(r) = run {
        binner = binner.with_run(r);
    }
    if let Some(v) = sort {
        binner = binner.with_sort_variant(v);
    }
    let ids = ctx.buffer::<u32>(total.max(1) as usize)?;
    let ranges = ctx.buffer::<[u32; 2]>(n_tiles.max(1) as usize)?;
    let mut rec = ctx.record()?;
    let refs = SplatRefs {
        means2d: &m,
        radii: &r,
        depths: &d,
    };
    binner.record(&mut rec, refs, n, tiles, total, &ids, &ranges)?;
    rec.submit_wait()?;
    Ok((
        ids.read_range(ctx, 0, total as usize)?,
        ranges.read_range(ctx, 0, n_tiles as usize)?,
    ))
}
