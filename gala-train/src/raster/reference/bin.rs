//! Tile binning: every visible splat is listed in each 16×16 tile its extent touches,
//! sorted by (tile, depth), with per-tile ranges into the sorted list.

use super::project::Splat;
use super::Real;
use crate::raster::TILE_SIZE;

/// Splats binned into tiles.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TileBins {
    /// Tiles across.
    pub tiles_x: u32,
    /// Tiles down.
    pub tiles_y: u32,
    /// Gaussian index per intersection, sorted by (tile, depth key, index).
    pub gaussian_ids: Vec<u32>,
    /// Per tile (row-major), `[start, end)` into `gaussian_ids`.
    pub tile_ranges: Vec<[u32; 2]>,
}

/// Tiles of a `width × height` image.
pub fn tile_grid(width: u32, height: u32) -> (u32, u32) {
    (width.div_ceil(TILE_SIZE), height.div_ceil(TILE_SIZE))
}

/// The 64-bit sort key of one intersection: tile id in the high word, the depth's
/// [`crate::raster::depth_key`] (monotone in depth) in the low word.
#[inline]
pub fn isect_key(tile: u32, depth: f32) -> u64 {
    ((tile as u64) << 32) | crate::raster::depth_key(depth) as u64
}

/// Per-splat intersection counts and their exclusive prefix sum (offsets), as the GPU
/// binning pass computes them.
pub fn tile_counts<T: Real>(
    splats: &[Splat<T>],
    tiles_x: u32,
    tiles_y: u32,
) -> (Vec<u32>, Vec<u32>) {
    let counts: Vec<u32> = splats
        .iter()
        .map(|s| {
            let r = s.tile_rect(tiles_x, tiles_y);
            (r[1] - r[0]) * (r[3] - r[2])
        })
        .collect();
    let mut offsets = Vec::with_capacity(counts.len());
    let mut acc = 0u32;
    for c in &counts {
        offsets.push(acc);
        acc += c;
    }
    (counts, offsets)
}

/// Unsorted (key, gaussian id) pairs in emit order: splat by splat, each splat's tiles
/// row-major — exactly what the GPU binning kernel writes.
pub fn isect_pairs<T: Real>(
    splats: &[Splat<T>],
    tiles_x: u32,
    tiles_y: u32,
) -> (Vec<u64>, Vec<u32>) {
    let mut keys = Vec::new();
    let mut ids = Vec::new();
    for (g, s) in splats.iter().enumerate() {
        let r = s.tile_rect(tiles_x, tiles_y);
        let d = s.depth.to_f64() as f32;
        for ty in r[2]..r[3] {
            for tx in r[0]..r[1] {
                keys.push(isect_key(ty * tiles_x + tx, d));
                ids.push(g as u32);
            }
        }
    }
    (keys, ids)
}

/// Per-tile ranges of a key list sorted by tile.
pub fn tile_ranges_of(sorted_keys: &[u64], n_tiles: usize) -> Vec<[u32; 2]> {
    let mut ranges = vec![[0u32; 2]; n_tiles];
    let mut i = 0usize;
    while i < sorted_keys.len() {
        let t = (sorted_keys[i] >> 32) as usize;
        let start = i;
        while i < sorted_keys.len() && (sorted_keys[i] >> 32) as usize == t {
            i += 1;
        }
        if t < n_tiles {
            ranges[t] = [start as u32, i as u32];
        }
    }
    ranges
}

/// Bins splats for a `width × height` image. The sort is stable on emit order, as an LSD
/// radix sort on the GPU is, so ties in depth keep Gaussian order.
pub fn bin<T: Real>(splats: &[Splat<T>], width: u32, height: u32) -> TileBins {
    let (tiles_x, tiles_y) = tile_grid(width, height);
    let (keys, ids) = isect_pairs(splats, tiles_x, tiles_y);
    let mut order: Vec<u32> = (0..keys.len() as u32).collect();
    order.sort_by_key(|&i| keys[i as usize]); // stable
    let sorted_keys: Vec<u64> = order.iter().map(|&i| keys[i as usize]).collect();
    let gaussian_ids = order.iter().map(|&i| ids[i as usize]).collect();
    TileBins {
        tiles_x,
        tiles_y,
        gaussian_ids,
        tile_ranges: tile_ranges_of(&sorted_keys, (tiles_x * tiles_y) as usize),
    }
}
