// Shared by the stage-2 attention-head kernels (train/stage2/gpu.rs; CPU twin
// train::head): push constants and the codebook buffer layout. Layout must match
// `HeadParams` in gpu.rs.
struct Params {
    batch: u32,          // B samples
    d: u32,              // d_ins = d_c (≤ MAXD)
    n_c: u32,            // codes
    d_lang: u32,         // MLP output width
    variant: u32,        // 0 a = P·V + q, 1 a = q (MLP only), 2 a = P·V (no residual)
    lambda_ent: f32,     // entropy weight actually applied (0 for MLP only / no entropy)
    inv_b: f32,          // 1 / B
    base: u32,           // first sample of this micro-batch in the index buffer
    w_q: u32,            // offsets into the flat parameter / gradient buffer (floats)
    b_q: u32,
    q_g: u32,            // q_norm.weight
    q_b: u32,            // q_norm.bias
    k_g: u32,
    k_b: u32,
    v_g: u32,
    v_b: u32,
    c_ins: u32,          // codebook_ins [n_c][d]
    c_lang: u32,         // codebook_lang [n_c][d]
    rows_per_chunk: u32, // two-pass reductions: rows per chunk
    chunks: u32,         // number of chunks
    pool_f16: u32,       // 1: the pool holds f16 pairs packed in u32 words, 0: f32 bits
}

var<immediate> pc: Params;

// Largest d the per-sample kernels hold in private arrays.
const MAXD: u32 = 32u;
const LN_EPS: f32 = 1e-5;

// The codebook buffer `codes` (written by head_codes.wgsl), each [n_c][d] row-major:
// K = LN_k(C_ins) at 0, V = LN_v(C_lang) at n_c·d, K̂ at 2·n_c·d, V̂ at 3·n_c·d, then 1/σ of
// the K rows at 4·n_c·d and of the V rows at 4·n_c·d + n_c.
fn k_at() -> u32 { return 0u; }
fn v_at() -> u32 { return pc.n_c * pc.d; }
fn hat_at(t: u32) -> u32 { return (2u + t) * pc.n_c * pc.d; }
fn inv_at(t: u32) -> u32 { return 4u * pc.n_c * pc.d + t * pc.n_c; }
