// The multigrid V-cycle's second, additive coarse space on the GPU: the free pieces' rigid-body
// modes, z += Z (Z^T A Z)^-1 Z^T r (six modes a piece: three translations, three rotations
// about its centroid). Mirrors `Rigid::apply` in src/solver/multigrid.rs. `rigid_project` runs
// one workgroup a piece: each invocation sums Z^T r over a strided share of the piece's nodes,
// the workgroup adds the shares in a fixed order (no atomics) and its first invocation
// multiplies by the piece's inverse; `rigid_add` adds the modes times those coefficients at
// each node.

const R: u32 = 3u;
const Z: u32 = 4u;
const FIXED: u32 = 15u;
const NONE: u32 = 0xffffffffu;

struct RigidParams {
    n: u32,
    pieces: u32,
    _a: u32,
    _b: u32,
}

@group(0) @binding(0) var<uniform> rp: RigidParams;
// the PCG state (pcg.wgsl's layout)
@group(0) @binding(1) var<storage, read_write> state: array<f32>;
@group(0) @binding(2) var<storage, read> node_rest: array<f32>;
// the nodes ordered by piece, and each piece's start (pieces + 1 entries)
@group(0) @binding(3) var<storage, read> order: array<u32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
// per piece: centroid (3), pad, inverse of Z^T A Z (36, row-major)
@group(0) @binding(5) var<storage, read> piece_data: array<f32>;
// per piece: the six coefficients (Z^T A Z)^-1 Z^T r
@group(0) @binding(6) var<storage, read_write> coeffs: array<f32>;
@group(0) @binding(7) var<storage, read> node_piece: array<u32>;

fn at(k: u32, i: u32) -> u32 {
    return (k * rp.n + i) * 3u;
}

fn vget(k: u32, i: u32) -> vec3<f32> {
    let o = at(k, i);
    return vec3<f32>(state[o], state[o + 1u], state[o + 2u]);
}

// The six modes at node i, relative to centre c: mode k's vector.
fn mode(k: u32, d: vec3<f32>) -> vec3<f32> {
    switch k {
        case 0u: { return vec3<f32>(1.0, 0.0, 0.0); }
        case 1u: { return vec3<f32>(0.0, 1.0, 0.0); }
        case 2u: { return vec3<f32>(0.0, 0.0, 1.0); }
        case 3u: { return vec3<f32>(0.0, -d.z, d.y); }
        case 4u: { return vec3<f32>(d.z, 0.0, -d.x); }
        default: { return vec3<f32>(-d.y, d.x, 0.0); }
    }
}

fn rel(p: u32, i: u32) -> vec3<f32> {
    let c = vec3<f32>(piece_data[40u * p], piece_data[40u * p + 1u], piece_data[40u * p + 2u]);
    return vec3<f32>(node_rest[3u * i], node_rest[3u * i + 1u], node_rest[3u * i + 2u]) - c;
}

var<workgroup> partial: array<array<f32, 6>, 64>;

@compute @workgroup_size(64)
fn rigid_project(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let p = wid.x;
    var y = array<f32, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (p < rp.pieces) {
        for (var j = offsets[p] + t; j < offsets[p + 1u]; j += 64u) {
            let i = order[j];
            if (state[at(FIXED, i)] != 0.0) {
                continue;
            }
            let r = vget(R, i);
            let d = rel(p, i);
            for (var k = 0u; k < 6u; k++) {
                y[k] += dot(mode(k, d), r);
            }
        }
    }
    partial[t] = y;
    workgroupBarrier();
    if (t == 0u && p < rp.pieces) {
        var s = array<f32, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var q = 0u; q < 64u; q++) {
            for (var k = 0u; k < 6u; k++) {
                s[k] += partial[q][k];
            }
        }
        for (var r = 0u; r < 6u; r++) {
            var c = 0.0;
            for (var k = 0u; k < 6u; k++) {
                c += piece_data[40u * p + 4u + 6u * r + k] * s[k];
            }
            coeffs[6u * p + r] = c;
        }
    }
}

@compute @workgroup_size(64)
fn rigid_add(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= rp.n) {
        return;
    }
    let p = node_piece[i];
    if (p == NONE || state[at(FIXED, i)] != 0.0) {
        return;
    }
    let d = rel(p, i);
    var z = vget(Z, i);
    for (var k = 0u; k < 6u; k++) {
        z += coeffs[6u * p + k] * mode(k, d);
    }
    let o = at(Z, i);
    state[o] = z.x;
    state[o + 1u] = z.y;
    state[o + 2u] = z.z;
}
