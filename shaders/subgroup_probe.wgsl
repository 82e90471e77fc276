// Reports the subgroup size the shader sees and checks subgroup arithmetic/ballot/shuffle
// and f16 storage work as the runtime enabled them (tests/gpu_runtime.rs).
enable f16;

@group(0) @binding(0) var<storage, read_write> out: array<u32>;
@group(0) @binding(1) var<storage, read_write> halves: array<f16>;

@compute @workgroup_size(64)
fn main(@builtin(local_invocation_index) li: u32,
        @builtin(subgroup_size) sg_size: u32,
        @builtin(subgroup_invocation_id) sg_id: u32) {
    let sum = subgroupAdd(1u);
    let ballot = subgroupBallot(true);
    let count = countOneBits(ballot.x) + countOneBits(ballot.y) + countOneBits(ballot.z) + countOneBits(ballot.w);
    let shuffled = subgroupShuffle(sg_id, (sg_id + 1u) % sg_size);
    out[li * 4u + 0u] = sg_size;
    out[li * 4u + 1u] = sum;
    out[li * 4u + 2u] = count;
    out[li * 4u + 3u] = shuffled;
    halves[li] = halves[li] * f16(2.0);
}
