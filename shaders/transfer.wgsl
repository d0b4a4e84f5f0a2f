// The multigrid's transfers between two levels, as gathers over padded rows (no float atomics).
// One entry point a direction, the same bindings: `restrict_rows` writes dst[dst_vec, j] =
// sum_s w_js src[src_vec, node_js] per coarse node j over the restriction rows; `prolong_rows` adds
// dst[dst_vec, i] += sum_s w_is src[src_vec, node_is] per finer node i over the prolongation
// rows, skipping held finer nodes. Mirrors `restrict` and `prolong_add` in
// src/solver/multigrid.rs (the same order of summation).

struct TransferParams {
    rows: u32,       // rows of the padded arrays = nodes of the level written
    cap: u32,        // row capacity
    src_n: u32,      // nodes of the level read
    dst_n: u32,      // nodes of the level written
    src_vec: u32,
    dst_vec: u32,
    dst_fixed: u32,  // the written level's held-flag vector (prolong)
    _pad: u32,
}

@group(0) @binding(0) var<uniform> tp: TransferParams;
@group(0) @binding(1) var<storage, read> row_nodes: array<u32>;
@group(0) @binding(2) var<storage, read> row_weights: array<f32>;
@group(0) @binding(3) var<storage, read> row_lens: array<u32>;
@group(0) @binding(4) var<storage, read> src: array<f32>;
@group(0) @binding(5) var<storage, read_write> dst: array<f32>;

// `start` plus the row's weighted sum, accumulated term by term as the CPU does.
fn gathered(j: u32, start: vec3<f32>) -> vec3<f32> {
    var acc = start;
    let base = j * tp.cap;
    for (var s = 0u; s < row_lens[j]; s++) {
        let o = (tp.src_vec * tp.src_n + row_nodes[base + s]) * 3u;
        acc += row_weights[base + s] * vec3<f32>(src[o], src[o + 1u], src[o + 2u]);
    }
    return acc;
}

@compute @workgroup_size(64)
fn restrict_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let j = gid.x;
    if (j >= tp.rows) {
        return;
    }
    let v = gathered(j, vec3<f32>(0.0));
    let o = (tp.dst_vec * tp.dst_n + j) * 3u;
    dst[o] = v.x;
    dst[o + 1u] = v.y;
    dst[o + 2u] = v.z;
}

@compute @workgroup_size(64)
fn prolong_rows(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= tp.rows) {
        return;
    }
    if (dst[(tp.dst_fixed * tp.dst_n + i) * 3u] != 0.0) {
        return;
    }
    let o = (tp.dst_vec * tp.dst_n + i) * 3u;
    let v = gathered(i, vec3<f32>(dst[o], dst[o + 1u], dst[o + 2u]));
    dst[o] = v.x;
    dst[o + 1u] = v.y;
    dst[o + 2u] = v.z;
}
