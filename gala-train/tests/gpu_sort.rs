//! GPU radix sort, scan and tile ranges against their CPU twins, exactly. Skips without a
//! Vulkan device unless GALA_REQUIRE_VULKAN=1.

use gala_train::gpu;
use gala_train::raster::sort::{self, RadixSort, Scan, SortBuffers, SortVariant};

const VARIANTS: [SortVariant; 2] = [SortVariant::Digit4, SortVariant::Digit8];

mod common;
use common::Rng;

/// Keys like the rasterizer's: tile ids below `tiles`, positive f32 depths (with ties).
fn keys(n: usize, tiles: u32, seed: u64) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let mut r = Rng(seed);
    let hi: Vec<u32> = (0..n).map(|_| r.next_u32() % tiles).collect();
    let lo: Vec<u32> = (0..n)
        .map(|_| {
            let v = r.next_u32();
            // 1 in 8 depths drawn from a tiny set, to exercise stability on ties.
            let d = if v & 7 == 0 {
                (v % 5) as f32
            } else {
                (v >> 8) as f32 * 1e-4 + 0.01
            };
            d.to_bits()
        })
        .collect();
    let vals: Vec<u32> = (0..n as u32).collect();
    (hi, lo, vals)
}

#[test]
fn sort_matches_stable_cpu_sort_for_awkward_sizes() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    for v in VARIANTS {
        for (i, &n) in [0usize, 1, 2, 63, 64, 65, 255, 257, 1000, 4097, 70_001]
            .iter()
            .enumerate()
        {
            let (hi, lo, vals) = keys(n, 300, 7 + i as u64);
            let got =
                sort::sort_pairs_gpu_with(&ctx, &hi, &lo, &vals, sort::bits_for(299), v).unwrap();
            let want = sort::sort_pairs_cpu(&hi, &lo, &vals);
            assert!(got == want, "n={n} {v:?}");
        }
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn sort_two_million_keys_full_64_bits() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let n = 2_000_003usize;
    let mut r = Rng(99);
    let hi: Vec<u32> = (0..n).map(|_| r.next_u32()).collect();
    let lo: Vec<u32> = (0..n).map(|_| r.next_u32()).collect();
    let vals: Vec<u32> = (0..n).map(|_| r.next_u32()).collect();
    let want = sort::sort_pairs_cpu(&hi, &lo, &vals);
    for v in VARIANTS {
        let got = sort::sort_pairs_gpu_with(&ctx, &hi, &lo, &vals, 32, v).unwrap();
        assert!(got == want, "{v:?}");
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn sort_reuses_scratch_for_smaller_inputs() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let s = RadixSort::new(&ctx, 50_000).unwrap();
    for (seed, n) in [(1u64, 50_000usize), (2, 777), (3, 12_345)] {
        let (hi, lo, vals) = keys(n, 4000, seed);
        let (bh, bl, bv) = (
            ctx.upload(&hi).unwrap(),
            ctx.upload(&lo).unwrap(),
            ctx.upload(&vals).unwrap(),
        );
        let mut rec = ctx.record().unwrap();
        let bufs = SortBuffers {
            hi: &bh,
            lo: &bl,
            vals: &bv,
        };
        s.record(&mut rec, &bufs, n as u32, sort::bits_for(3999), 32)
            .unwrap();
        rec.submit_wait().unwrap();
        let want = sort::sort_pairs_cpu(&hi, &lo, &vals);
        assert_eq!(bh.read(&ctx).unwrap(), want.0);
        assert_eq!(bl.read(&ctx).unwrap(), want.1);
        assert_eq!(bv.read(&ctx).unwrap(), want.2);
    }
    // Too many pairs for the scratch is an error.
    let b = ctx.buffer::<u32>(60_000).unwrap();
    let mut rec = ctx.record().unwrap();
    let bufs = SortBuffers {
        hi: &b,
        lo: &b,
        vals: &b,
    };
    assert!(s.record(&mut rec, &bufs, 60_000, 8, 32).is_err());
    drop(rec);
    gpu::assert_clean(&ctx);
}

#[test]
fn scan_matches_cpu_across_levels() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let mut r = Rng(5);
    // 1 level, 2 levels and 3 levels (TOP_MAX 1024, BLOCK 256).
    for m in [1usize, 1000, 1025, 200_000, 300_001] {
        let data: Vec<u32> = (0..m).map(|_| r.next_u32() % 1000).collect();
        let b = ctx.upload(&data).unwrap();
        let scan = Scan::new(&ctx, m as u32).unwrap();
        let mut rec = ctx.record().unwrap();
        scan.record(&mut rec, &b, m as u32).unwrap();
        rec.submit_wait().unwrap();
        let mut want = data.clone();
        sort::exclusive_scan_cpu(&mut want);
        assert_eq!(b.read(&ctx).unwrap(), want, "m={m}");
    }
    gpu::assert_clean(&ctx);
}

#[test]
fn tile_ranges_match_cpu() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let (hi, lo, vals) = keys(20_000, 500, 11);
    let (sorted_tiles, _, _) = sort::sort_pairs_cpu(&hi, &lo, &vals);
    // 600 tiles: the last hundred are empty and must stay [0, 0).
    let b = ctx.upload(&sorted_tiles).unwrap();
    let ranges = ctx.buffer::<[u32; 2]>(600).unwrap();
    let mut rec = ctx.record().unwrap();
    sort::record_tile_ranges(&mut rec, &b, sorted_tiles.len() as u32, &ranges).unwrap();
    rec.submit_wait().unwrap();
    let want = sort::tile_ranges_cpu(&sorted_tiles, 600);
    assert_eq!(ranges.read(&ctx).unwrap(), want);
    assert!(want[550] == [0, 0] && want[0][0] == 0 && want[499][1] == 20_000);
    gpu::assert_clean(&ctx);
}

#[test]
fn binning_matches_cpu_twin() {
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let (w, h) = (333u32, 250u32);
    let tiles = (w.div_ceil(16), h.div_ceil(16));
    let mut r = Rng(21);
    let n = 5_001usize;
    let mut means = vec![];
    let mut radii = vec![];
    let mut depths = vec![];
    for i in 0..n {
        // Centres on and off screen, exact tile borders, culled splats.
        let x = (r.next_u32() % 500) as f32 - 80.0 + if i % 7 == 0 { 0.0 } else { 0.37 };
        let y = (r.next_u32() % 400) as f32 - 70.0;
        let rad = if i % 11 == 0 {
            [0, 0]
        } else {
            [
                (r.next_u32() % 40) as i32 + 1,
                (r.next_u32() % 40) as i32 + 1,
            ]
        };
        means.push([x, y]);
        radii.push(rad);
        depths.push(0.1 + (r.next_u32() % 1000) as f32 * 0.01);
    }
    let (m, rd, dp) = (
        ctx.upload(&means).unwrap(),
        ctx.upload(&radii).unwrap(),
        ctx.upload(&depths).unwrap(),
    );
    let splats = sort::SplatRefs {
        means2d: &m,
        radii: &rd,
        depths: &dp,
    };
    let offsets = ctx.buffer::<u32>(n + 1).unwrap();
    let scan = Scan::new(&ctx, n as u32 + 1).unwrap();
    let mut rec = ctx.record().unwrap();
    sort::record_bin_count(&mut rec, splats, n as u32, tiles, &offsets, &scan).unwrap();
    rec.submit_wait().unwrap();
    let (want_off, want_hi, want_lo, want_ids) = sort::bin_cpu(&means, &radii, &depths, tiles);
    assert_eq!(offsets.read(&ctx).unwrap(), want_off);
    let total = want_off[n] as usize;
    assert!(total > n, "{total}");
    let (hi, lo, ids) = (
        ctx.buffer::<u32>(total).unwrap(),
        ctx.buffer::<u32>(total).unwrap(),
        ctx.buffer::<u32>(total).unwrap(),
    );
    let out = SortBuffers {
        hi: &hi,
        lo: &lo,
        vals: &ids,
    };
    let mut rec = ctx.record().unwrap();
    sort::record_bin_emit(&mut rec, splats, n as u32, tiles, &offsets, &out).unwrap();
    rec.submit_wait().unwrap();
    assert_eq!(hi.read(&ctx).unwrap(), want_hi);
    assert_eq!(lo.read(&ctx).unwrap(), want_lo);
    assert_eq!(ids.read(&ctx).unwrap(), want_ids);
    gpu::assert_clean(&ctx);
}

#[test]
fn depth_first_binning_matches_sorted_twin() {
    use gala_train::raster::depth_bin::depth_bin_gpu;
    let Some(ctx) = gpu::test_context() else {
        return;
    };
    let (w, h) = (333u32, 250u32);
    let tiles = (w.div_ceil(16), h.div_ceil(16));
    let mut r = Rng(23);
    for n in [1usize, 77, 5_001, 40_000] {
        let mut means = vec![];
        let mut radii = vec![];
        let mut depths = vec![];
        for i in 0..n {
            let x = (r.next_u32() % 500) as f32 - 80.0 + if i % 7 == 0 { 0.0 } else { 0.37 };
            let y = (r.next_u32() % 400) as f32 - 70.0;
            let rad = if i % 11 == 5 {
                [0, 0]
            } else {
                [
                    (r.next_u32() % 40) as i32 + 1,
                    (r.next_u32() % 40) as i32 + 1,
                ]
            };
            means.push([x, y]);
            radii.push(rad);
            // Few distinct depths: many ties, which must keep Gaussian order.
            // and every fifth spread over 1e-3..1e3, so every digit of the key varies.
            depths.push(if i % 5 == 2 {
                1e-3 * 10f32.powf((r.next_u32() % 6000) as f32 * 1e-3)
            } else {
                0.1 + (r.next_u32() % 300) as f32 * 0.01
            });
        }
        let (_, hi, lo, ids) = sort::bin_cpu(&means, &radii, &depths, tiles);
        let (s_hi, _, s_ids) = sort::sort_pairs_cpu(&hi, &lo, &ids);
        let want_ranges = sort::tile_ranges_cpu(&s_hi, (tiles.0 * tiles.1) as usize);
        for run in [None, Some(1), Some(32), Some(1000)] {
            for sort in VARIANTS.map(Some) {
                let (got_ids, got_ranges) =
                    depth_bin_gpu(&ctx, &means, &radii, &depths, tiles, run, sort).unwrap();
                assert_eq!(got_ids, s_ids, "n {n} run {run:?} {sort:?}");
                assert_eq!(got_ranges, want_ranges, "n {n} run {run:?} {sort:?}");
            }
        }
    }
    gpu::assert_clean(&ctx);
}
