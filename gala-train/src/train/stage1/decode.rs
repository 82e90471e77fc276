//! GPU wrappers of the Scaffold-GS decoding kernels (`shaders/scaffold_*.wgsl`); CPU twin
//! in [`super::reference`] (same shapes, documented there). All kernels run one lane per
//! anchor; buffer lengths are checked here because the kernels do no bounds checks.

use crate::gpu::{self, Buffer, Recorder};
use crate::raster::reference::CameraModel;
use crate::{Camera, Error, Result};

use super::reference::DecodeDims;

/// Push constants of every `scaffold_*` kernel (layout of `shaders/include/scaffold_params.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DecodeParams {
    /// World→camera rows, `w` = translation.
    pub rot: [[f32; 4]; 3],
    /// Camera centre (world), `w` unused.
    pub center: [f32; 4],
    /// `fx, fy, cx, cy`.
    pub intr: [f32; 4],
    /// Anchors N.
    pub n: u32,
    /// Neural Gaussians per anchor K.
    pub k: u32,
    /// Geometry feature width F.
    pub feat_dim: u32,
    /// Instance feature width D.
    pub ins_dim: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Floats per Gaussian in the compositor's gradient record.
    pub grad_stride: u32,
    /// Weight of the volume regulariser per Gaussian (λ / number of Gaussians).
    pub reg_scale: f32,
    /// Slot of the gradient record the densification statistic reads: 0 = ∂L/∂mean2d
    /// (Scaffold-GS), [`ABSGRAD_SLOT`] = Σ|∂L_pixel/∂mean2d| (AbsGS / gsplat's absgrad).
    pub stats_slot: u32,
    /// `scaffold_stats`: 1 = row `a` of the kernel is anchor `rows[a]` (a culled step's
    /// compacted rows), 0 = identity.
    use_rows: u32,
    _pad: [u32; 2],
}

/// Record slot of the per-pixel absolute mean2d gradient sum (raster::backward's layout).
pub const ABSGRAD_SLOT: u32 = 7;

/// Record slot of ∂L/∂colour (raster::backward's layout; `COLOR_SLOT` of the shaders).
pub const COLOR_SLOT: usize = 9;

impl DecodeParams {
    /// Parameters for `dims` seen from `cam`.
    pub fn new(dims: &DecodeDims, cam: &Camera, grad_stride: u32, reg_scale: f32) -> Self {
        let m = CameraModel::<f32>::new(cam);
        let row = |r: usize| [m.rot[r][0], m.rot[r][1], m.rot[r][2], m.trans[r]];
        DecodeParams {
            rot: [row(0), row(1), row(2)],
            center: [m.center[0], m.center[1], m.center[2], 0.0],
            intr: [m.fx, m.fy, m.cx, m.cy],
            n: dims.n as u32,
            k: dims.k as u32,
            feat_dim: dims.feat_dim as u32,
            ins_dim: dims.ins_dim as u32,
            width: cam.width,
            height: cam.height,
            grad_stride,
            reg_scale,
            stats_slot: 0,
            use_rows: 0,
            _pad: [0; 2],
        }
    }
    /// The same, with the densification statistic read from record slot `slot`.
    pub fn with_stats_slot(self, slot: u32) -> Self {
        DecodeParams {
            stats_slot: slot,
            ..self
        }
    }
    fn dims(&self) -> DecodeDims {
        DecodeDims {
            n: self.n as usize,
            k: self.k as usize,
            feat_dim: self.feat_dim as usize,
            ins_dim: self.ins_dim as usize,
        }
    }
}

fn check(what: &str, lens: &[(usize, usize)]) -> Result<()> {
    for (i, &(have, need)) in lens.iter().enumerate() {
        if have < need {
            return Err(Error::invalid(format!(
                "{what}: buffer {i} holds {have} values, {need} needed"
            )));
        }
    }
    Ok(())
}

/// Records the decoder input `[N][F + 4]` from anchors `[N][3]` and features `[N][F]`.
pub fn record_inputs<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    anchors: &'a Buffer<f32>,
    feats: &'a Buffer<f32>,
    inputs: &'a Buffer<f32>,
) -> Result<()> {
    let d = p.dims();
    check(
        "scaffold inputs",
        &[
            (anchors.len(), d.n * 3),
            (feats.len(), d.n * d.feat_dim),
            (inputs.len(), d.n * d.input_dim()),
        ],
    )?;
    if d.n == 0 {
        return Ok(());
    }
    let k = rec
        .ctx()
        .kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_INPUTS, "main", 3)?;
    rec.dispatch(
        &k,
        &[anchors.bind(), feats.bind(), inputs.bind()],
        p,
        gpu::groups_for(p.n, 64),
    )
}

/// Records the neural Gaussians' means, linear scales, quaternions and f32 feature words.
#[allow(clippy::too_many_arguments)]
pub fn record_assemble<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    anchors: &'a Buffer<f32>,
    offsets: &'a Buffer<f32>,
    log_scaling: &'a Buffer<f32>,
    cov: &'a Buffer<f32>,
    ins: &'a Buffer<f32>,
    means: &'a Buffer<f32>,
    scales: &'a Buffer<f32>,
    quats: &'a Buffer<[f32; 4]>,
    features: &'a Buffer<u32>,
) -> Result<()> {
    let d = p.dims();
    let m = d.gaussians();
    check(
        "scaffold assemble",
        &[
            (anchors.len(), d.n * 3),
            (offsets.len(), m * 3),
            (log_scaling.len(), d.n * 6),
            (cov.len(), m * 7),
            (ins.len(), m * d.ins_dim),
            (means.len(), m * 3),
            (scales.len(), m * 3),
            (quats.len(), m),
            (features.len(), m * d.ins_dim),
        ],
    )?;
    if d.n == 0 {
        return Ok(());
    }
    let k = rec
        .ctx()
        .kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_ASSEMBLE, "main", 9)?;
    rec.dispatch(
        &k,
        &[
            anchors.bind(),
            offsets.bind(),
            log_scaling.bind(),
            cov.bind(),
            ins.bind(),
            means.bind(),
            scales.bind(),
            quats.bind(),
            features.bind(),
        ],
        p,
        gpu::groups_for(p.n, 64),
    )
}

/// Inputs of [`record_assemble_backward`] that come from the forward state and the
/// rasterizer's backward.
#[derive(Clone, Copy)]
pub struct AssembleBackwardInputs<'a> {
    /// Offsets `[N][K][3]`.
    pub offsets: &'a Buffer<f32>,
    /// Log-scaling `[N][6]`.
    pub log_scaling: &'a Buffer<f32>,
    /// Covariance MLP output `[N][K][7]`.
    pub cov: &'a Buffer<f32>,
    /// Opacity MLP output (tanh) `[N·K]`.
    pub opacity: &'a Buffer<f32>,
    /// ∂L/∂means `[N·K][3]`.
    pub g_means: &'a Buffer<f32>,
    /// ∂L/∂linear scales `[N·K][3]`.
    pub g_scales: &'a Buffer<f32>,
    /// ∂L/∂quaternions `[N·K]`.
    pub g_quats: &'a Buffer<[f32; 4]>,
    /// The compositor's gradient record `[N·K][grad_stride]`.
    pub record: &'a Buffer<f32>,
}

/// Outputs of [`record_assemble_backward`] (overwritten).
#[derive(Clone, Copy)]
pub struct AssembleBackwardOutputs<'a> {
    /// ∂L/∂offsets `[N][K][3]`.
    pub offsets: &'a Buffer<f32>,
    /// ∂L/∂log-scaling `[N][6]`.
    pub log_scaling: &'a Buffer<f32>,
    /// ∂L/∂cov `[N][K][7]`.
    pub cov: &'a Buffer<f32>,
    /// ∂L/∂colour `[N·K][3]`.
    pub color: &'a Buffer<f32>,
    /// ∂L/∂instance feature `[N·K][D]`.
    pub ins: &'a Buffer<f32>,
}

/// Records the VJP of [`record_assemble`] plus the volume regulariser (`p.reg_scale`).
pub fn record_assemble_backward<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    i: &AssembleBackwardInputs<'a>,
    o: &AssembleBackwardOutputs<'a>,
) -> Result<()> {
    let d = p.dims();
    let m = d.gaussians();
    if (p.grad_stride as usize) < 12 + d.ins_dim {
        return Err(Error::invalid("scaffold backward: grad_stride too small"));
    }
    check(
        "scaffold assemble backward",
        &[
            (i.offsets.len(), m * 3),
            (i.log_scaling.len(), d.n * 6),
            (i.cov.len(), m * 7),
            (i.opacity.len(), m),
            (i.g_means.len(), m * 3),
            (i.g_scales.len(), m * 3),
            (i.g_quats.len(), m),
            (i.record.len(), m * p.grad_stride as usize),
            (o.offsets.len(), m * 3),
            (o.log_scaling.len(), d.n * 6),
            (o.cov.len(), m * 7),
            (o.color.len(), m * 3),
            (o.ins.len(), m * d.ins_dim),
        ],
    )?;
    if d.n == 0 {
        return Ok(());
    }
    let k =
        rec.ctx()
            .kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_ASSEMBLE_BACKWARD, "main", 13)?;
    rec.dispatch(
        &k,
        &[
            i.offsets.bind(),
            i.log_scaling.bind(),
            i.cov.bind(),
            i.opacity.bind(),
            i.g_means.bind(),
            i.g_scales.bind(),
            i.g_quats.bind(),
            i.record.bind(),
            o.offsets.bind(),
            o.log_scaling.bind(),
            o.cov.bind(),
            o.color.bind(),
            o.ins.bind(),
        ],
        p,
        gpu::groups_for(p.n, 64),
    )
}

/// Records `∂L/∂f_g [N][F]` = Σ of the first F columns of three input gradients `[N][F + 4]`.
pub fn record_inputs_backward<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    d_inputs: [&'a Buffer<f32>; 3],
    d_feats: &'a Buffer<f32>,
) -> Result<()> {
    let d = p.dims();
    let s = d.n * d.input_dim();
    check(
        "scaffold inputs backward",
        &[
            (d_inputs[0].len(), s),
            (d_inputs[1].len(), s),
            (d_inputs[2].len(), s),
            (d_feats.len(), d.n * d.feat_dim),
        ],
    )?;
    if d.n == 0 {
        return Ok(());
    }
    let k = rec
        .ctx()
        .kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_INPUTS_BACKWARD, "main", 4)?;
    rec.dispatch(
        &k,
        &[
            d_inputs[0].bind(),
            d_inputs[1].bind(),
            d_inputs[2].bind(),
            d_feats.bind(),
        ],
        p,
        gpu::groups_for(p.n, 64),
    )
}

/// Densification statistics of one view (accumulated; zero them to start a window).
#[derive(Clone, Copy)]
pub struct StatsBuffers<'a> {
    /// Σ ‖∂L/∂mean2d‖ (NDC) per neural Gaussian `[N·K]`.
    pub grad_accum: &'a Buffer<f32>,
    /// Views in which the neural Gaussian was drawn `[N·K]`.
    pub grad_count: &'a Buffer<f32>,
    /// Σ of positive opacities per anchor `[N]`.
    pub opacity_accum: &'a Buffer<f32>,
    /// Views in which the anchor was in the frustum `[N]`.
    pub anchor_count: &'a Buffer<f32>,
}

/// Records the statistics update of one view from the last backward's record.
pub fn record_stats<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    anchors: &'a Buffer<f32>,
    radii: &'a Buffer<[i32; 2]>,
    opacity: &'a Buffer<f32>,
    record: &'a Buffer<f32>,
    s: &StatsBuffers<'a>,
) -> Result<()> {
    record_stats_rows(rec, p, None, anchors, radii, opacity, record, s)
}

/// [`record_stats`] for a culled step: the kernel's `p.n` rows (anchors `[n][3]`, radii,
/// opacities and record of their `n·K` Gaussians) are the kept anchors `rows[0..n]`
/// (from [`record_cull`]); the statistics stay indexed by anchor (`[N·K]`, `[N]` of the
/// whole set, `total` anchors), and a culled anchor counts as not seen.
#[allow(clippy::too_many_arguments)]
pub fn record_stats_rows<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    rows: Option<(&'a Buffer<u32>, usize)>,
    anchors: &'a Buffer<f32>,
    radii: &'a Buffer<[i32; 2]>,
    opacity: &'a Buffer<f32>,
    record: &'a Buffer<f32>,
    s: &StatsBuffers<'a>,
) -> Result<()> {
    let d = p.dims();
    let m = d.gaussians();
    let total = rows.map_or(d.n, |r| r.1);
    check(
        "scaffold stats",
        &[
            (anchors.len(), d.n * 3),
            (radii.len(), m),
            (opacity.len(), m),
            (record.len(), m * p.grad_stride as usize),
            (s.grad_accum.len(), total * d.k),
            (s.grad_count.len(), total * d.k),
            (s.opacity_accum.len(), total),
            (s.anchor_count.len(), total),
            (rows.map_or(d.n, |r| r.0.len()), d.n),
        ],
    )?;
    if d.n == 0 {
        return Ok(());
    }
    let k = rec
        .ctx()
        .kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_STATS, "main", 9)?;
    let p = DecodeParams {
        use_rows: rows.is_some() as u32,
        ..*p
    };
    rec.dispatch(
        &k,
        &[
            anchors.bind(),
            radii.bind(),
            opacity.bind(),
            record.bind(),
            s.grad_accum.bind(),
            s.grad_count.bind(),
            s.opacity_accum.bind(),
            s.anchor_count.bind(),
            // Unread with use_rows = 0; any buffer fills the binding.
            rows.map_or(s.anchor_count.bind(), |r| r.0.bind()),
        ],
        &p,
        gpu::groups_for(p.n, 64),
    )
}

/// Buffers of [`record_cull`]: per anchor `[N]` the keep flag, its row among the kept
/// (`u32::MAX` when culled), the kept anchors in order `[N]` (first `count` used) and the
/// count `[1]`.
#[derive(Clone, Copy)]
pub struct CullBuffers<'a> {
    /// 1 kept, 0 culled, `[N]`.
    pub keep: &'a Buffer<u32>,
    /// Kept anchors in ascending order, `[N]` (first `count[0]` valid).
    pub rows: &'a Buffer<u32>,
    /// Row of each anchor among the kept, `u32::MAX` when culled, `[N]`.
    pub slot: &'a Buffer<u32>,
    /// Number kept, `[1]`.
    pub count: &'a Buffer<u32>,
}

/// Records the frustum culling of `p.n` anchors for `p`'s camera
/// (`shaders/scaffold_cull.wgsl`; twin [`super::reference::cull_anchors`]): an anchor is
/// culled only when none of its K neural Gaussians can pass the projection's culling,
/// whatever the decoders output (rule in the shader's header and docs/stage1.md).
pub fn record_cull<'a>(
    rec: &mut Recorder<'a>,
    p: &DecodeParams,
    anchors: &'a Buffer<f32>,
    offsets: &'a Buffer<f32>,
    log_scaling: &'a Buffer<f32>,
    out: &CullBuffers<'a>,
) -> Result<()> {
    let d = p.dims();
    check(
        "scaffold cull",
        &[
            (anchors.len(), d.n * 3),
            (offsets.len(), d.gaussians() * 3),
            (log_scaling.len(), d.n * 6),
            (out.keep.len(), d.n),
            (out.rows.len(), d.n),
            (out.slot.len(), d.n),
            (out.count.len(), 1),
        ],
    )?;
    let ctx = rec.ctx();
    let bind = [
        anchors.bind(),
        offsets.bind(),
        log_scaling.bind(),
        out.keep.bind(),
        out.rows.bind(),
        out.slot.bind(),
        out.count.bind(),
    ];
    if d.n == 0 {
        rec.fill(out.count, 0);
        return Ok(());
    }
    let f = ctx.kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_CULL, "flags", 7)?;
    rec.dispatch(&f, &bind, p, gpu::groups_for(p.n, 64))?;
    let c = ctx.kernel::<DecodeParams>(gpu::shaders::SCAFFOLD_CULL, "compact", 7)?;
    rec.dispatch(&c, &bind, p, [1, 1, 1])
}
