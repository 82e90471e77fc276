// Shared by the fused linear-layer kernels (train/ops/mlp.rs): push constants and the
// activations. Layout must match `LinearParams` in mlp.rs.
struct Params {
    batch: u32,          // B rows
    inputs: u32,         // in
    outputs: u32,        // out
    act: u32,            // 0 identity, 1 relu, 2 tanh, 3 sigmoid
    w_off: u32,          // W [out][in] at params[w_off..]
    b_off: u32,          // b [out] at params[b_off..]
    rows_per_chunk: u32, // weight-gradient partial sums: rows per chunk
    chunks: u32,         // number of chunks (ceil(B / rows_per_chunk))
    accumulate: u32,     // 1: add into the outputs, 0: overwrite
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

var<immediate> pc: Params;

// act(z), numerically stable forms (no inf intermediates).
fn activate(z: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(z, 0.0); }
        case 2u: {
            let t = exp(-2.0 * abs(z));
            let r = (1.0 - t) / (1.0 + t);
            return select(r, -r, z < 0.0);
        }
        case 3u: {
            let e = exp(-abs(z));
            let s = 1.0 / (1.0 + e);
            return select(s, e * s, z < 0.0);
        }
        default: { return z; }
    }
}

// act'(z) written in terms of the saved output y = act(z).
fn activate_grad(y: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return select(0.0, 1.0, y > 0.0); }
        case 2u: { return 1.0 - y * y; }
        case 3u: { return y * (1.0 - y); }
        default: { return 1.0; }
    }
}

// Outputs (forward), inputs (dx) or gradient columns (dW) one invocation computes: the
// block index is workgroup_id.z, so the weight loads are the same for the whole
// workgroup (scalar/broadcast loads) and each row element loaded is used BLK times.
const BLK: u32 = 16u;

// Outputs, inputs or gradient rows of one block in the shuffle kernels (`*_shuffle.wgsl`):
// lane l % SB loads the block's l-th value and the block reads all SB by subgroupShuffle,
// so those kernels need a subgroup of at least SB lanes.
const SB: u32 = 8u;
