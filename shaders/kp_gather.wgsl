// Pass 2 of the matrix-free K p, one invocation per node: (K p)_node = -sum of the forces its
// (point, slot) entries received in pass 1, summed in the order of the inverse adjacency (no
// float atomics). Mirrors `gather` in src/solver/kernels.rs.

struct Params {
    point_count: u32,
    cap: u32,
    node_count: u32,
    node_cap: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> node_slots: array<u32>;
@group(0) @binding(2) var<storage, read> node_lens: array<u32>;
@group(0) @binding(3) var<storage, read> slots: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.node_count) {
        return;
    }
    let n = node_lens[i];
    let base = i * params.node_cap;
    var acc = vec3<f32>(0.0);
    for (var s = 0u; s < n; s++) {
        let f = node_slots[base + s];
        acc += vec3<f32>(slots[3u * f], slots[3u * f + 1u], slots[3u * f + 2u]);
    }
    out[3u * i] = -acc.x;
    out[3u * i + 1u] = -acc.y;
    out[3u * i + 2u] = -acc.z;
}
