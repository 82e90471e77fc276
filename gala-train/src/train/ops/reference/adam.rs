//! Adam and the row gather on the CPU, like `shaders/adam.wgsl` / `shaders/gather_rows.wgsl`.

use super::super::adam::AdamConfig;

/// One Adam step (PyTorch's formulation, like the kernel) over `params[offset..offset+len]`
/// with state `m`, `v` (same layout as `params`); `step` is 1-based. The bias corrections
/// are computed in f64 and applied in f32 as the kernel does.
///
/// # Panics
/// When a slice is shorter than `offset + len` (the twin is for tests).
#[allow(clippy::too_many_arguments)]
pub fn adam_step(
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    offset: usize,
    len: usize,
    lr: f32,
    step: u32,
    cfg: &AdamConfig,
) {
    let (step_size, inv_sqrt_bc2) = cfg.corrections(lr, step);
    let (b1, b2) = (cfg.beta1, cfg.beta2);
    for k in offset..offset + len {
        let g = grads[k];
        let mk = b1 * m[k] + (1.0 - b1) * g;
        let vk = b2 * v[k] + (1.0 - b2) * (g * g);
        m[k] = mk;
        v[k] = vk;
        params[k] -= step_size * (mk / (vk.sqrt() * inv_sqrt_bc2 + cfg.eps));
    }
}

/// [`adam_step`] on rows of `row_width` floats (`len` whole rows from `offset`): only rows
/// `r` with `keep[r] != 0` are stepped, the others keep their parameters and moments (the
/// `masked` entry of `shaders/adam.wgsl`).
///
/// # Panics
/// When a slice is too short or `row_width` is 0 (the twin is for tests).
#[allow(clippy::too_many_arguments)]
pub fn adam_step_masked(
    params: &mut [f32],
    grads: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    offset: usize,
    len: usize,
    lr: f32,
    step: u32,
    cfg: &AdamConfig,
    keep: &[u32],
    row_width: usize,
) {
    for (r, &k) in keep.iter().enumerate().take(len / row_width) {
        if k != 0 {
            let o = offset + r * row_width;
            adam_step(params, grads, m, v, o, row_width, lr, step, cfg);
        }
    }
}

/// `dst[r][j] = src[index[r]][j]` for `r < index.len()`, `j < width`; an index at or past
/// the rows of `src` (`u32::MAX` = a new row) gives a zero row.
pub fn gather_rows(src: &[f32], index: &[u32], width: usize) -> Vec<f32> {
    let src_rows = src.len().checked_div(width).unwrap_or(0);
    let mut dst = vec![0f32; index.len() * width];
    for (r, &s) in index.iter().enumerate() {
        if (s as usize) < src_rows {
            let s = s as usize;
            dst[r * width..(r + 1) * width].copy_from_slice(&src[s * width..(s + 1) * width]);
        }
    }
    dst
}
