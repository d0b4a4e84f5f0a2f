// Vertex normals, one invocation per render vertex: the unit sum of the (area-weighted) normals
// of the triangles around it, gathered over a vertex -> triangle padded row (continued in
// overflow rows where a vertex has more triangles than a row holds; no float atomics),
// the skin's and the cut faces' apart (the cap triangles are [cap_start, cap_end)), so that a
// renderer can keep a cut face's rim sharp. A vertex on no triangle of a kind gets (0, 1, 0).
// Mirrors `surface::split_normals` in src/surface/mod.rs. Reads the positions surface_map.wgsl
// wrote.

struct Params {
    vertex_count: u32,
    cap: u32,
    cap_start: u32,
    cap_end: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> vertex_tris: array<u32>;
@group(0) @binding(2) var<storage, read> vertex_tri_lens: array<u32>;
@group(0) @binding(3) var<storage, read> triangles: array<u32>;
@group(0) @binding(4) var<storage, read> positions: array<f32>;
@group(0) @binding(5) var<storage, read_write> normals: array<f32>;
@group(0) @binding(6) var<storage, read_write> cap_normals: array<f32>;

fn pos(i: u32) -> vec3<f32> {
    return vec3<f32>(positions[3u * i], positions[3u * i + 1u], positions[3u * i + 2u]);
}

fn unit_or_up(n: vec3<f32>) -> vec3<f32> {
    let l = length(n);
    if (l > 0.0) {
        return n / l;
    }
    return vec3<f32>(0.0, 1.0, 0.0);
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let v = gid.x;
    if (v >= params.vertex_count) {
        return;
    }
    var skin = vec3<f32>(0.0);
    var cap = vec3<f32>(0.0);
    // the vertex's row, continued in overflow rows: a full row's last slot names the next
    var left = vertex_tri_lens[v];
    var row = v;
    loop {
        let here = select(params.cap - 1u, left, left <= params.cap);
        for (var s = 0u; s < here; s++) {
            let t = vertex_tris[row * params.cap + s];
            let a = pos(triangles[3u * t]);
            let b = pos(triangles[3u * t + 1u]);
            let c = pos(triangles[3u * t + 2u]);
            let n = cross(b - a, c - a);
            if (t >= params.cap_start && t < params.cap_end) {
                cap += n;
            } else {
                skin += n;
            }
        }
        left -= here;
        if (left == 0u) {
            break;
        }
        row = vertex_tris[row * params.cap + params.cap - 1u];
    }
    let sn = unit_or_up(skin);
    let cn = unit_or_up(cap);
    normals[3u * v] = sn.x;
    normals[3u * v + 1u] = sn.y;
    normals[3u * v + 2u] = sn.z;
    cap_normals[3u * v] = cn.x;
    cap_normals[3u * v + 1u] = cn.y;
    cap_normals[3u * v + 2u] = cn.z;
}
