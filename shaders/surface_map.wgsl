// Surface mapping, one invocation per render vertex: x_v = X_v + sum_i w_vi u_i over the
// vertex's padded row. Mirrors `SurfaceMapping::positions_into` in src/surface.rs.

struct Params {
    vertex_count: u32,
    cap: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> vertex_nodes: array<u32>;
@group(0) @binding(2) var<storage, read> vertex_lens: array<u32>;
@group(0) @binding(3) var<storage, read> weights: array<f32>;
@group(0) @binding(4) var<storage, read> rest: array<f32>;
@group(0) @binding(5) var<storage, read> u: array<f32>;
@group(0) @binding(6) var<storage, read_write> positions: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let v = gid.x;
    if (v >= params.vertex_count) {
        return;
    }
    let base = v * params.cap;
    var x = vec3<f32>(rest[3u * v], rest[3u * v + 1u], rest[3u * v + 2u]);
    for (var s = 0u; s < vertex_lens[v]; s++) {
        let n = vertex_nodes[base + s];
        x += weights[base + s] * vec3<f32>(u[3u * n], u[3u * n + 1u], u[3u * n + 2u]);
    }
    positions[3u * v] = x.x;
    positions[3u * v + 1u] = x.y;
    positions[3u * v + 2u] = x.z;
}
