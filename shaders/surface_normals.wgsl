// Vertex normals, one invocation per render vertex: the unit sum of the (area-weighted) normals
// of the triangles around it, gathered over a vertex -> triangle padded row (no float atomics).
// Mirrors `SurfaceMapping::normals` in src/surface.rs. Reads the positions surface_map.wgsl wrote.

struct Params {
    vertex_count: u32,
    cap: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> vertex_tris: array<u32>;
@group(0) @binding(2) var<storage, read> vertex_tri_lens: array<u32>;
@group(0) @binding(3) var<storage, read> triangles: array<u32>;
@group(0) @binding(4) var<storage, read> positions: array<f32>;
@group(0) @binding(5) var<storage, read_write> normals: array<f32>;

fn pos(i: u32) -> vec3<f32> {
    return vec3<f32>(positions[3u * i], positions[3u * i + 1u], positions[3u * i + 2u]);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let v = gid.x;
    if (v >= params.vertex_count) {
        return;
    }
    var n = vec3<f32>(0.0);
    for (var s = 0u; s < vertex_tri_lens[v]; s++) {
        let t = vertex_tris[v * params.cap + s];
        let a = pos(triangles[3u * t]);
        let b = pos(triangles[3u * t + 1u]);
        let c = pos(triangles[3u * t + 2u]);
        n += cross(b - a, c - a);
    }
    let l = length(n);
    if (l > 0.0) {
        n = n / l;
    }
    normals[3u * v] = n.x;
    normals[3u * v + 1u] = n.y;
    normals[3u * v + 2u] = n.z;
}
