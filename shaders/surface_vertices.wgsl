// Writes a body's deformed surface into its Bevy mesh's vertex buffer on the device, one
// invocation per Bevy vertex: the position and normal of the surface vertex it shows (`map`),
// the cut faces' own vertices (from `cap_from` on) taking the cut faces' normals, into the
// interleaved vertex layout (`stride` words a vertex, the position and the normal at their
// attribute offsets). Reads what surface_map.wgsl and surface_normals.wgsl wrote; the other
// attributes (UVs, colours) are left as Bevy uploaded them.

struct Params {
    count: u32,
    cap_from: u32,
    // the mesh's first vertex in the bound range, in words
    base: u32,
    stride: u32,
    position_at: u32,
    normal_at: u32,
    surface_vertices: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> positions: array<f32>;
@group(0) @binding(2) var<storage, read> normals: array<f32>;
@group(0) @binding(3) var<storage, read> cap_normals: array<f32>;
@group(0) @binding(4) var<storage, read> map: array<u32>;
@group(0) @binding(5) var<storage, read_write> vertices: array<u32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.count) {
        return;
    }
    let v = map[i];
    if (v >= params.surface_vertices) {
        return;
    }
    let o = params.base + i * params.stride;
    for (var k = 0u; k < 3u; k++) {
        vertices[o + params.position_at + k] = bitcast<u32>(positions[3u * v + k]);
        let n = select(normals[3u * v + k], cap_normals[3u * v + k], i >= params.cap_from);
        vertices[o + params.normal_at + k] = bitcast<u32>(n);
    }
}
